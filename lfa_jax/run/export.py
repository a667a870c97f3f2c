"""Restoring a trained policy for evaluation, and exporting its params alone.

`load_agent(agents, workdir)` accepts a training workdir (config.json + checkpoints/, or a
params-only pack) or an exported folder (config.json + params/), as a `layout.Workdir` or
its path: everything needed to rebuild the networks is in the saved config.
`export_params(agents, workdir, out)` writes the latter: the params without optimiser
state, small enough to commit. `agents` is the `lfa_jax.agents` package (the entry points
pass it in): its `module(algo)` builds the state to restore into and evaluates; this module
imports no algorithm.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax import config as config_lib
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluation
from lfa_jax.run import layout
from lfa_jax.nets import networks as nets

# How an evaluation acts: on the policy's mode, or by sampling it (the values of eval.policy).
POLICIES = config_lib.EVAL_POLICIES


@dataclasses.dataclass
class LoadedPolicy:
  """One seed's saved params loaded for acting: their config, where they came from, and their algorithm's module."""
  config: object
  params: nets.Params
  source: str
  kind: object  # the algorithm's module (`lfa_jax.agents.module(algo)`): it evaluates these params

  def eval_seeds(self, episodes: int, seed_set: str = "dev") -> list[int]:
    """`episodes` seeds of `seed_set`: 'dev' (tuning), 'report' (final figures) or 'select' (see evaluation)."""
    return evaluation.env_seeds(self.config, seed_set, episodes)

  def evaluate(self, seeds: Sequence[int], max_steps: int = 100_000, video: Optional[str] = None,
               seed_set: str = "explicit", policy: str = "greedy") -> dict:
    """Returns on `seeds`; the summary names their `seed_set` ('dev', 'report', 'select' or 'explicit').

    `policy`: 'greedy' acts on the policy's mode, 'sample' samples it (LFA only); `video`: an
    mp4 of episode 0 (LFA only). The algorithm's module (`kind.evaluate_saved`) runs the episodes.
    """
    return self.kind.evaluate_saved(self, seeds, max_steps=max_steps, video=video, seed_set=seed_set, policy=policy)


def load_agent(agents, workdir, step: Optional[int] = None, seed_index: int = 0, algo: str = "lfa") -> LoadedPolicy:
  """The policy of algorithm `algo` in `workdir` (a `layout.Workdir`, or the path of one to open).

  A workdir gives the seed at position `seed_index` of its seeds, from checkpoint `step`
  (default: the best by evaluation return, else the latest); an exported folder its one set
  of params. `agents`: the `lfa_jax.agents` package. A folder of another algorithm raises
  CheckpointError.
  """
  wd = layout.Workdir.of(workdir)
  ckpt_lib.check_algo(wd.config, algo, wd.path)
  config, params, source = layout.load_params(agents, wd, seed_index, step)
  return LoadedPolicy(config, params, source, agents.module(algo))


def export_params(agents, workdir, out: str | os.PathLike, step: Optional[int] = None,
                  seed_index: int = 0) -> Path:
  """Writes out/config.json and out/params (params only) of one LFA seed from a workdir's checkpoint."""
  policy = load_agent(agents, workdir, step, seed_index)
  out = Path(out).absolute()
  out.mkdir(parents=True, exist_ok=True)
  ckpt_lib.write_config(out, policy.config)
  ckpt_lib.save_params(out / layout.PARAMS_DIR, policy.params)
  return out


class VideoRecorder:
  """Frames of three panels: the observation, its VAE reconstruction, the decoded prediction of the next frame."""

  def __init__(self, params: nets.Params, scale: int = 3):
    self.params = params
    self.scale = scale
    self.frames = []
    spec = params.spec

    @jax.jit
    def panels(params, obs, mu, action, carry):
      recon = nets.decode(params, mu[None])[0]
      if spec.recurrent:  # one LSTM step from the carry after this step, on (mu_t, a_t)
        pred = nets.decode(params, nets.predict_step(params, carry[None], mu[None], action[None])[1])[0]
      elif spec.use_predictor:
        pred = nets.decode(params, nets.predict(params, mu[None], action[None]))[0]
      else:
        pred = jnp.zeros_like(recon)
      return recon, pred

    self._panels = panels

  def add(self, k, obs, out) -> None:
    carry = jnp.asarray(out.carry) if self.params.spec.recurrent else None
    recon, pred = self._panels(self.params, obs, jnp.asarray(out.mu), jnp.asarray(out.action), carry)
    row = np.concatenate([obs / 255.0, np.asarray(recon), np.asarray(pred)], axis=1)
    if row.shape[-1] == 1:
      row = np.repeat(row, 3, axis=-1)
    row = np.repeat(np.repeat(row, self.scale, axis=0), self.scale, axis=1)
    self.frames.append((np.clip(row, 0, 1) * 255).astype(np.uint8))

  def write(self, path: str) -> None:
    """Writes the video atomically (a temporary file beside it, then a rename), creating its folder."""
    import imageio.v2 as imageio
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")  # same suffix: imageio picks the format by it
    imageio.mimwrite(tmp, self.frames, fps=15, macro_block_size=1)
    os.replace(tmp, path)
