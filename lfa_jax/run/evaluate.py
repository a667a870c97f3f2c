"""Evaluating a saved agent end to end, as bin/evaluate.py does: which agent, which seeds, what is printed and written.

`evaluate_workdir` needs only a workdir: its config.json and checkpoints/ (or params/, the
exported params without optimiser state; see `lfa_jax.run.export`), and for a workdir of
several seeds the position of one seed (`seed_index`). Seeds default to the run's
'report' set (`seed_set`), which never overlaps the training seeds nor the 'select' seeds on
which the in-training evaluations chose the best checkpoint; the printed line and the JSON
(seed_set, seeds) say which set was used. Frame-stack baselines (config algo ppo_stack,
sac_stack) evaluate through `evaluate_baseline`: greedy policy, no video.

The episode loop itself is `lfa_jax.run.evaluation`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import export

SEED_SETS = ("report", "select")
POLICIES = (*export.POLICIES, "random")


def check_request(episodes: int, max_steps: int, seeds: Optional[Sequence[int]]) -> None:
  """Raises ValueError for counts below 1 or an empty explicit seed list."""
  if episodes < 1:
    raise ValueError(f"--episodes must be >= 1, got {episodes}")
  if max_steps < 1:
    raise ValueError(f"--max_steps must be >= 1, got {max_steps}")
  if seeds is not None and not seeds:
    raise ValueError("--seeds is empty: give comma-separated integers (--seeds 1,2,3), or drop it to evaluate "
                     "--episodes episodes on the config's evaluation seeds")


def seed_text(summary: dict) -> str:
  """'report seeds 1500003..1500102' and the like, for the printed summary."""
  seeds = summary["seeds"]
  span = f"{seeds[0]}..{seeds[-1]}" if seeds == list(range(seeds[0], seeds[0] + len(seeds))) else ",".join(map(str, seeds))
  note = {"report": ", disjoint from the checkpoint-selection seeds",
          "select": ", the checkpoint-selection seeds"}.get(summary["seed_set"], "")
  return f"{summary['seed_set']} seeds {span}{note}"


def saved_algo(workdir) -> str:
  """The algorithm of the workdir's config.json (LFA's when it cannot be read: loading then says what is wrong)."""
  try:
    return ckpt_lib.saved_algo(ckpt_lib.load_config_dict(workdir))
  except ckpt_lib.CheckpointError:
    return ckpt_lib.DEFAULT_ALGO


def _seed_index(workdir, seed_index: Optional[int]) -> int:
  """The seed position to load: required for a workdir of several seeds, 0 (its only seed) otherwise."""
  from lfa_jax.run import layout
  seeds = layout.read_seeds(workdir) if (Path(workdir) / ckpt_lib.CONFIG_FILE).exists() else [None]
  if seed_index is None:
    if len(seeds) > 1:
      raise export.CheckpointError(f"{workdir} is a multi-seed workdir (seeds {seeds}): pass --seed_index i")
    return 0
  return seed_index


def load_agent(workdir, step: Optional[int] = None, seed_index: Optional[int] = None) -> export.Agent:
  """The LFA agent of a workdir, or of seed `seed_index` of a multi-seed one (which needs it)."""
  if seed_index is None and (Path(workdir) / export.PARAMS_DIR).exists():
    return export.load_agent(workdir, step=step)
  return export.load_agent(workdir, step=step, seed_index=_seed_index(workdir, seed_index))


def _evaluate_baseline(workdir: str, algo: str, step, episodes, seeds, seed_set, policy, video, max_steps,
                       seed_index) -> dict:
  """Frame-stack baselines: no reconstruction video, same seeds and summary."""
  if video:
    raise ValueError(f"--video shows VAE reconstructions; algo {algo!r} has no VAE")
  if policy != "greedy":
    raise ValueError("--policy sample is for LFA agents; the baselines evaluate their greedy policy")
  summary = evaluate_baseline(workdir, seeds, episodes, step, max_steps, seed_set,
                               seed_index=_seed_index(workdir, seed_index))
  print(f"{summary['env']} ({algo}): return {summary['mean']:.1f} +- {summary['std']:.1f} over "
        f"{summary['episodes']} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; source {summary['source']}; "
        f"{seed_text(summary)})")
  return summary


def evaluate_workdir(workdir: str, step: Optional[int] = None, episodes: int = 10,
                     seeds: Optional[Sequence[int]] = None, seed_set: str = "report", policy: str = "greedy",
                     out: Optional[str] = None, video: Optional[str] = None, max_steps: int = 100_000,
                     seed_index: Optional[int] = None) -> dict:
  """Evaluates the agent saved in `workdir` (module docstring), prints one line and writes `out` as JSON.

  `step`: the checkpoint (default: the best by eval return, else the latest). `seeds`: explicit
  episode seeds, overriding `episodes` and `seed_set`. `policy`: 'greedy' (the mode), 'sample', or
  'random' (a uniformly random policy on the same env and seeds: the floor to read the agent against).
  `video`: an mp4 of episode 0 (frame | reconstruction | predicted next frame; LFA only).
  Returns the summary; a mistake in the arguments or an unusable workdir raises ValueError or
  CheckpointError.
  """
  check_request(episodes, max_steps, seeds)
  if seed_set not in SEED_SETS:
    raise ValueError(f"--seed_set must be one of {SEED_SETS}, got {seed_set!r}")
  seeds = list(seeds) if seeds else None
  algo = saved_algo(workdir)
  if policy == "random":
    summary = evaluate_random(workdir, episodes, seeds, seed_set, max_steps, seed_index)
  elif algo != "lfa":
    summary = _evaluate_baseline(workdir, algo, step, episodes, seeds, seed_set, policy, video, max_steps,
                                 seed_index)
  else:
    agent = load_agent(workdir, step, seed_index)
    used_set = "explicit" if seeds else seed_set
    seeds = seeds or agent.eval_seeds(episodes, used_set)
    summary = agent.evaluate(seeds, max_steps=max_steps, video=video, seed_set=used_set, policy=policy)
    print(f"{agent.config.env_name} ({policy} policy): return {summary['mean']:.1f} +- {summary['std']:.1f} "
          f"over {len(seeds)} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; source {agent.source}; "
          f"{seed_text(summary)})")
  if out:
    with open(out, "w") as f:
      json.dump(summary, f, indent=2)
  return summary


def evaluate_baseline(workdir, seeds: Optional[Sequence[int]] = None, episodes: int = 10, step: Optional[int] = None,
             max_steps: int = 100_000, seed_set: str = "report", seed_index: int = 0) -> dict:
  """Deterministic returns of a baseline workdir's checkpoint (best by eval return, else the latest).

  `seed_index`: the position of the seed in the workdir's seeds. Without `seeds`, `episodes`
  seeds of `seed_set` ('report' or 'select', see `lfa_jax.run.evaluation`); the summary's seed_set
  is 'explicit' when `seeds` are given.
  """
  from lfa_jax import agents
  from lfa_jax import envs as envs_lib
  from lfa_jax.run import evaluation
  from lfa_jax.nets import networks as nets
  from lfa_jax.data import framestack
  from lfa_jax.run import layout
  config, params, source = layout.load_params(workdir, seed_index, step)
  algo = config.algo
  mod = agents.module(algo)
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


def evaluate_random(workdir, episodes: int = 10, seeds: Optional[Sequence[int]] = None, seed_set: str = "report",
                    max_steps: int = 100_000, seed_index: Optional[int] = None) -> dict:
  """A uniformly random policy on the env and evaluation seeds of a workdir's run (no params are loaded)."""
  from lfa_jax import envs as envs_lib
  from lfa_jax.run import evaluation
  from lfa_jax.nets import networks as nets
  from lfa_jax.run import layout
  from lfa_jax.run import seeds as seeds_lib
  config = ckpt_lib.load_config(workdir)
  if (Path(workdir) / layout.SEEDS_FILE).exists():
    config = seeds_lib.seed_config(config, layout.seed_index(workdir, _seed_index(workdir, seed_index)))
  used_set = "explicit" if seeds else seed_set
  seeds = seeds or evaluation.env_seeds(config, seed_set, episodes)
  policy = evaluation.RandomPolicy(nets.ActionSpec.from_space(envs_lib.action_space_of(config)), seed=seeds[0])
  returns = evaluation.run_episodes(policy, envs_lib.make_env_fn(config), seeds, max_steps)
  summary = {"env": config.env_name, "source": "uniform random policy", "policy": "random", "seed_set": used_set,
             "seeds": [int(s) for s in seeds], "returns": [float(r) for r in returns], "mean": float(np.mean(returns)),
             "std": float(np.std(returns)), "min": float(np.min(returns)), "max": float(np.max(returns)),
             "episodes": len(seeds)}
  print(f"{config.env_name} (random policy): return {summary['mean']:.1f} +- {summary['std']:.1f} over "
        f"{len(seeds)} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; {seed_text(summary)})")
  return summary
