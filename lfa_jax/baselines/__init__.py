"""Frame-stack baselines in LFA's harness: `ppo_stack` and `sac_stack` (SPEC, paper table 5).

Both take `env.frame_stack` frames as input channels of LFA's encoder CNN and run
in LFA's training loop (`lfa_jax.agents`) on the same envs, seeds, evaluation,
checkpoints and metrics. `evaluate(workdir, seeds)` dispatches on the saved algo.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from lfa_jax.config import BASELINES


def module(algo: str):
  """The module of a baseline algo."""
  if algo == "ppo_stack":
    from lfa_jax.baselines import ppo_stack
    return ppo_stack
  if algo == "sac_stack":
    from lfa_jax.baselines import sac_stack
    return sac_stack
  raise ValueError(f"{algo!r} is not a frame-stack baseline; expected one of {BASELINES}")


def evaluate(workdir, seeds: Optional[Sequence[int]] = None, episodes: int = 10, step: Optional[int] = None,
             max_steps: int = 100_000, seed_set: str = "report", seed_index: int = 0) -> dict:
  """Deterministic returns of a baseline workdir's checkpoint (best by eval return, else the latest).

  `seed_index`: the position of the seed in the workdir's seeds. Without `seeds`, `episodes`
  seeds of `seed_set` ('report' or 'select', see `lfa_jax.evaluation`); the summary's seed_set
  is 'explicit' when `seeds` are given.
  """
  from lfa_jax import envs as envs_lib
  from lfa_jax import evaluation
  from lfa_jax import networks as nets
  from lfa_jax.baselines import framestack
  from lfa_jax.run import layout
  config, params, source = layout.load_params(workdir, seed_index, step)
  algo = config.algo
  mod = module(algo)
  if seeds is None:
    seeds = evaluation.env_seeds(config, seed_set, episodes)
  else:
    seed_set = "explicit"
  spec = nets.ActionSpec.from_space(envs_lib.action_space_of(config))
  low = None if spec.discrete else np.asarray(spec.low)
  high = None if spec.discrete else np.asarray(spec.high)
  returns = framestack.evaluate_stacked(mod.act_deterministic, params, envs_lib.make_env_fn(config), seeds,
                                        int(config.env.frame_stack), low, high, max_steps=max_steps)
  return {"env": config.env_name, "algo": algo, "source": source, "seed_set": seed_set, "seeds": [int(s) for s in seeds],
          "returns": [float(r) for r in returns], "mean": float(np.mean(returns)), "std": float(np.std(returns)),
          "min": float(np.min(returns)), "max": float(np.max(returns)), "episodes": len(seeds)}
