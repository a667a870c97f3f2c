"""Frame-stack baselines in LFA's harness: `ppo_stack` and `sac_stack` (SPEC, paper table 5).

Both take `env.frame_stack` frames as input channels of LFA's encoder CNN and run
on the same envs, seeds, evaluation, checkpoints and metrics as LFA. `config.algo`
picks the algorithm; `train(config, workdir)` and `evaluate(workdir, seeds)`
dispatch on it.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

BASELINES = ("ppo_stack", "sac_stack")


def module(algo: str):
  """The module of a baseline algo."""
  if algo == "ppo_stack":
    from lfa_jax.baselines import ppo_stack
    return ppo_stack
  if algo == "sac_stack":
    from lfa_jax.baselines import sac_stack
    return sac_stack
  raise ValueError(f"{algo!r} is not a frame-stack baseline; expected one of {BASELINES}")


def train(config, workdir: str, progress: bool = True) -> dict:
  return module(config.algo).train(config, workdir, progress)


def evaluate(workdir, seeds: Optional[Sequence[int]] = None, episodes: int = 10, step: Optional[int] = None,
             max_steps: int = 100_000) -> dict:
  """Deterministic returns of a baseline workdir's checkpoint (best by eval return, else the latest)."""
  from lfa_jax import checkpoint as ckpt_lib
  from lfa_jax import networks as nets
  from lfa_jax import trainer as lfa_trainer
  from lfa_jax.baselines import common, framestack
  algo = ckpt_lib.saved_algo(ckpt_lib.load_config_dict(workdir))
  mod = module(algo)
  config, params, source = mod.load(workdir, step)
  if seeds is None:
    base = int(config.seed) * 1000 + int(config.eval.seed_offset)
    seeds = [base + j for j in range(int(episodes))]
  spec = nets.ActionSpec.from_space(common.action_space_of(config))
  low = None if spec.discrete else np.asarray(spec.low)
  high = None if spec.discrete else np.asarray(spec.high)
  returns = framestack.evaluate_stacked(mod.act_deterministic, params, lfa_trainer.make_env_fn(config), seeds,
                                        int(config.env.frame_stack), low, high, max_steps=max_steps)
  return {"env": config.env_name, "algo": algo, "source": source, "seeds": [int(s) for s in seeds],
          "returns": [float(r) for r in returns], "mean": float(np.mean(returns)), "std": float(np.std(returns)),
          "min": float(np.min(returns)), "max": float(np.max(returns)), "episodes": len(seeds)}


def train_seeds(config, seeds: Sequence[int], workdir, progress: bool = True) -> dict:
  """Trains `config` once per seed, one after another, into `<workdir>/seed_<s>/` (each a full workdir).

  That is the per-seed layout `bin/report.py` reads (`seed_<s>/metrics.jsonl`). The baselines do
  not vmap seeds: on XLA CPU that is slower than a loop (SPEC), and their env loops are per run.
  Running again resumes: finished seeds return at once, an interrupted one continues.
  """
  import copy
  from pathlib import Path
  out = {}
  for s in seeds:
    c = copy.deepcopy(config)
    with c.unlocked() if hasattr(c, "unlocked") else _nullcontext():
      c.seed = int(s)
    out[int(s)] = train(c, str(Path(workdir) / f"seed_{int(s)}"), progress)
    if out[int(s)].get("stopped"):
      break
  return out


class _nullcontext:
  def __enter__(self):
    return self

  def __exit__(self, *exc):
    return False
