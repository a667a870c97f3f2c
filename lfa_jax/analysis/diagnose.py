"""Representation health as printed tables: of a saved agent (bin/health.py) and of Stage 1 under several settings (bin/rep_levers.py).

`workdir_health` measures a trained LFA agent on held-out random-policy frames and prints KL
(total), active units, the share of the mean-frame-to-perfect NLL gap that the reconstruction
closes (at z = mu and at a posterior sample), pixel R^2 and the predictor's error against
copying the latent; its grid shows frames, their reconstructions, the next frames and the
decoded predictions of them.

`stage1_levers` trains a fresh VAE + predictor per setting (a list of config overrides of one
base config) with `pretrain_step` for a number of updates on the same random-policy frames, and
measures every setting on the same held-out frames every few updates: one row per
measurement, printed and written as JSON.

`lfa_jax.agents.lfa_health` defines every figure.
"""

from __future__ import annotations

import json
import time
from typing import Optional, Sequence

import jax
import numpy as np

from lfa_jax import config as config_lib
from lfa_jax import envs as envs_lib
from lfa_jax.agents import lfa_health
from lfa_jax.errors import UsageError
from lfa_jax.nets import networks as nets
from lfa_jax.agents import lfa_losses
from lfa_jax.run import plan
from lfa_jax.run import seeds as seeds_lib

SUMMARY = ("kl_total", "active_units", "gap_closed_mu", "gap_closed_sample", "pixel_r2_mu", "pixel_r2_sample",
           "pred_vs_copy", "nll_mean_frame", "nll_floor", "nll_recon_mu", "nll_recon_sample")
# What a user can get wrong here besides lfa_jax.cli's USER_ERRORS: a workdir whose agent has no decoder.
USER_ERRORS = (lfa_health.HealthError,)


def workdir_health(workdir, step: Optional[int] = None, frames: int = 1024, out: Optional[str] = None,
                   grid: Optional[str] = None, ceiling_steps: int = 0, ceiling_frames: int = 10_000) -> dict:
  """Health figures of the agent in `workdir` (checkpoint `step`: default best, else latest) on `frames`
  held-out frames, printed; written as JSON to `out` and as a PNG grid to `grid` when given.

  With `ceiling_steps` > 0, also fits fresh one-frame and two-frame predictors for that many
  steps on the frozen encoder over `ceiling_frames` random-policy frames of the training
  seeds (`lfa_jax.analysis.ceiling`), and adds their figures under 'predictor_ceiling'.
  """
  if frames < 2:
    raise UsageError(f"--frames must be >= 2, got {frames}")
  if ceiling_steps < 0 or (ceiling_steps and ceiling_frames < 100):
    raise UsageError(f"--ceiling_steps must be >= 0 and --ceiling_frames >= 100, got {ceiling_steps} and "
                     f"{ceiling_frames}")
  figures, params, held = saved_health(workdir, step, frames)
  if grid:
    lfa_health.write_grid(params, held, grid)
  print(f"{figures['source']}: {figures['frames']} held-out frames of {figures['env']}")
  for k in SUMMARY:
    v = figures[k]
    print(f"  {k:18s} {v if v is None or isinstance(v, int) else round(v, 4)}")
  if ceiling_steps:
    from lfa_jax.analysis import ceiling
    from lfa_jax.run import checkpoint as ckpt_lib
    train = training_seed_frames(ckpt_lib.load_config(workdir), ceiling_frames)
    figures["predictor_ceiling"] = ceiling.predictor_ceiling(params, train, held, ceiling_steps,
                                                             agent_ratio=figures["pred_vs_copy"])
    for name, fig in figures["predictor_ceiling"].items():
      if isinstance(fig, dict):
        print(f"  fresh predictor, {name:10s} held-out error / copying {fig['held_vs_copy']:.4f} "
              f"(validation {fig['val_vs_copy']:.4f} at step {fig['step']}, {fig['examples']} training pairs)")
  if out:
    with open(out, "w") as f:
      json.dump(figures, f, indent=1)
    print(f"wrote {out}")
  if grid:
    print(f"wrote {grid}")
  return figures


def setting(base, spec: str):
  """(name, config) of one setting 'name:key=value,key=value' over a copy of `base`."""
  name, _, overrides = spec.partition(":")
  return name, plan.apply_overrides(base.copy_and_resolve_references(), list(filter(None, overrides.split(","))))


def training_seed_frames(config, frames: int) -> lfa_health.HeldOut:
  """`frames` random-policy frames of `config`'s envs on its training env seeds (one env per train.num_envs)."""
  seeds = [seeds_lib.train_env_seed(config, i) for i in range(int(config.train.num_envs))]
  return lfa_health.collect_frames(envs_lib.make_env_fn(config), seeds, frames)


def frames_for(config, train_frames: int, held_frames: int, cache: Optional[str] = None):
  """(training frames, held-out frames) of random-policy play in `config`'s envs, from / to the npz `cache`."""
  if cache:
    try:
      z = np.load(cache)
      return (lfa_health.HeldOut(z["tr_obs"], z["tr_actions"], z["tr_successor"]),
              lfa_health.HeldOut(z["ho_obs"], z["ho_actions"], z["ho_successor"]))
    except FileNotFoundError:
      pass
  train = training_seed_frames(config, train_frames)
  held = lfa_health.collect_frames(envs_lib.make_env_fn(config),
                                   lfa_health.health_seeds(config.seed, int(config.train.num_envs)),
                                   held_frames)
  if cache:
    np.savez(cache, tr_obs=train.obs, tr_actions=train.actions, tr_successor=train.successor,
             ho_obs=held.obs, ho_actions=held.actions, ho_successor=held.successor)
  return train, held


def stage1_levers(base, settings: Sequence[str], updates: int = 300, every: int = 100, train_frames: int = 10_000,
                  held_frames: int = 1024, cache: Optional[str] = None, out: Optional[str] = None,
                  command: str = "") -> list[dict]:
  """Stage 1 of `base` under each setting ('name:key=value,...'), side by side (module docstring).

  Returns the rows; `out` gets them as JSON with `command` (the command line that made them).
  """
  train, held = frames_for(base, train_frames, held_frames, cache)
  print(f"{len(train)} training frames ({int(train.successor.sum())} pairs), {len(held)} held-out frames", flush=True)
  rows = []
  for spec in settings:
    name, config = setting(base, spec)
    t0 = time.perf_counter()
    for u, state, m, batch in pretrain_on_frames(config, train, updates):
      if u % every == 0 or u == updates:
        jax.block_until_ready(m)
        train_s = time.perf_counter() - t0
        fig = lfa_health.measure(state.params, held, config.loss.recon, float(config.loss.recon_sigma))
        norms = lfa_health.term_grad_norms(state.params, batch, None, jax.random.PRNGKey(1), config.loss)
        row = {"setting": name, "updates": u, "train_s": train_s, **{k: v for k, v in fig.items()
                                                                     if not isinstance(v, list)}, **norms}
        rows.append(row)
        pvc = row["pred_vs_copy"]
        print(f"{name:>14} u={u:5d} {train_s:7.1f}s  kl={row['kl_total']:7.2f} active={row['active_units']:2d} "
              f"gap_mu={row['gap_closed_mu']:.3f} gap_z={row['gap_closed_sample']:.3f} "
              f"r2_mu={row['pixel_r2_mu']:.3f} pred/copy={pvc if pvc is None else round(pvc, 3)} "
              f"nonfinite={int(m['nonfinite'])}", flush=True)
        t0 = time.perf_counter() - train_s  # the measuring is not training time
  if out:
    with open(out, "w") as f:
      json.dump({"command": command, "rows": rows}, f, indent=1)
  return rows


def pretrain_on_frames(config, frames: lfa_health.HeldOut, updates: int, seed: int = 0):
  """Stage 1 from scratch on `frames`: yields (update, state, metrics, batch) after each pre-training update.

  A fresh train state for `config` takes `updates` `pretrain_step`s, each on
  `train.pretrain_batch` (by default `train.rep_batch`) within-episode pairs drawn without
  replacement by a Generator seeded with `seed`. The state is donated to the next step: use
  it before asking for the next.
  """
  from lfa_jax.agents import learner as learner_lib
  from lfa_jax.agents import lfa
  state = lfa.build_state(config)
  step = learner_lib.Learner(config).pretrain_step
  pairs = np.nonzero(frames.successor)[0]
  rng = np.random.default_rng(seed)
  batch_size = config_lib.pretrain_batch(config)
  for u in range(1, int(updates) + 1):
    idx = rng.choice(pairs, batch_size, replace=False)
    batch = lfa_losses.RepBatch(frames.obs[idx], frames.actions[idx], frames.obs[idx + 1],
                                np.ones(len(idx), np.float32))
    state, metrics = step(state, batch)
    yield u, state, metrics, batch


def saved_health(path, step: Optional[int] = None, frames: int = 1024) -> tuple[dict, nets.Params, lfa_health.HeldOut]:
  """Health figures of a training workdir or an exported folder (best checkpoint, else latest, else `step`)."""
  from lfa_jax.run import checkpoint as ckpt_lib
  from lfa_jax import agents
  from lfa_jax.run import export
  config = ckpt_lib.load_config(path)
  if config.get("algo", "lfa") != "lfa":
    raise lfa_health.HealthError(f"{path} holds a {config.algo!r} agent, which has no decoder: representation "
                                 f"health is defined for the LFA agent only")
  agent = export.load_agent(agents, path, step)
  held = lfa_health.held_out_for(agent.config, frames)
  figures = lfa_health.measure(agent.params, held, agent.config.loss.recon, float(agent.config.loss.recon_sigma))
  figures.update(source=agent.source, env=agent.config.env_name)
  return figures, agent.params, held
