#!/usr/bin/env python
"""Evaluate a trained agent with the deterministic policy.

  python bin/evaluate.py --workdir runs/takecover --episodes 100 --out eval.json
  python bin/evaluate.py --workdir results/takecover --video takecover.mp4
  python bin/evaluate.py --workdir runs/ablate/joint --seed_index 2   # one seed of a multi-seed run

Needs only the workdir: its config.json and checkpoints/ (or params/, the exported
params without optimiser state; see `lfa_jax.export`). Seeds default to the run's
'report' set (--seed_set), which never overlaps the training seeds nor the 'select'
seeds on which the in-training evaluations chose the best checkpoint; the printed line
and the --out JSON (seed_set, seeds) say which set was used.
"""

import json
import sys
from pathlib import Path

from absl import app, flags

from lfa_jax import cli, export

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir, or a folder written by export.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint number (default: the best by eval return, else the latest).")
_EPISODES = flags.DEFINE_integer("episodes", 10, "Number of episodes.")
_SEEDS = flags.DEFINE_list("seeds", None, "Explicit episode seeds (overrides --episodes and --seed_set).")
_SEED_SET = flags.DEFINE_enum("seed_set", "report", ["report", "select"],
                              "Seeds to evaluate on: 'report' (disjoint from the checkpoint-selection seeds) or "
                              "'select' (those the in-training evaluations, and so the best checkpoint, used).")
_POLICY = flags.DEFINE_enum("policy", "greedy", ["greedy", "sample"],
                            "Act on the policy's mode (argmax / mean), or sample it (no exploration noise).")
_OUT = flags.DEFINE_string("out", None, "Write the returns and summary as JSON here.")
_VIDEO = flags.DEFINE_string("video", None, "Record episode 0 as an mp4: frame | reconstruction | predicted next frame.")
_MAX_STEPS = flags.DEFINE_integer("max_steps", 100_000, "Step cap per episode.")
_SEED_INDEX = flags.DEFINE_integer("seed_index", None, "Multi-seed workdir (bin/ablate.py): evaluate the seed at "
                                   "this position of its seeds.json alone.")
flags.mark_flag_as_required("workdir")


def _episode_seeds():
  """The explicit --seeds as ints (None when not given); raises ValueError for an empty or non-integer list."""
  if _SEEDS.value is None:
    return None
  if not _SEEDS.value:
    raise ValueError("--seeds is empty: give comma-separated integers (--seeds 1,2,3), or drop it to evaluate "
                     "--episodes episodes on the config's evaluation seeds")
  try:
    return [int(s) for s in _SEEDS.value]
  except ValueError:
    raise ValueError(f"--seeds must be comma-separated integers, got {','.join(_SEEDS.value)!r}") from None


def _check_counts() -> None:
  if _EPISODES.value < 1:
    raise ValueError(f"--episodes must be >= 1, got {_EPISODES.value}")
  if _MAX_STEPS.value < 1:
    raise ValueError(f"--max_steps must be >= 1, got {_MAX_STEPS.value}")


def _evaluate_baseline(algo: str) -> int:
  """Frame-stack baselines (config algo ppo_stack / sac_stack): no reconstruction video, same seeds and summary."""
  from lfa_jax import baselines
  workdir = _WORKDIR.value
  if _SEED_INDEX.value is not None:  # a bin/ablate.py baseline folder: seed_<s>/ is a full workdir
    seeds_file = Path(workdir) / baselines.SEEDS_FILE
    if not seeds_file.exists():
      print(f"error: --seed_index is for bin/ablate.py variant folders (with {baselines.SEEDS_FILE}); "
            f"{workdir} is a single run: drop --seed_index", file=sys.stderr)
      return 2
    run_seeds = json.loads(seeds_file.read_text())["seeds"]
    if not 0 <= _SEED_INDEX.value < len(run_seeds):
      print(f"error: --seed_index {_SEED_INDEX.value} is out of range: {workdir} holds seeds {run_seeds} "
            f"(indices 0..{len(run_seeds) - 1})", file=sys.stderr)
      return 2
    workdir = str(Path(workdir) / f"seed_{run_seeds[_SEED_INDEX.value]}")
  elif (Path(workdir) / baselines.SEEDS_FILE).exists():
    run_seeds = json.loads((Path(workdir) / baselines.SEEDS_FILE).read_text())["seeds"]
    print(f"error: {workdir} is a bin/ablate.py folder of {algo!r} with seeds {run_seeds}: pass --seed_index i",
          file=sys.stderr)
    return 2
  if _VIDEO.value:
    print(f"error: --video shows VAE reconstructions; algo {algo!r} has no VAE", file=sys.stderr)
    return 2
  if _POLICY.value != "greedy":
    print("error: --policy sample is for LFA agents; the baselines evaluate their greedy policy", file=sys.stderr)
    return 2
  seeds = _episode_seeds()
  try:
    summary = baselines.evaluate(workdir, seeds, _EPISODES.value, _STEP.value, _MAX_STEPS.value, _SEED_SET.value)
  except (export.CheckpointError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{summary['env']} ({algo}): return {summary['mean']:.1f} +- {summary['std']:.1f} over "
        f"{summary['episodes']} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; source {summary['source']}; "
        f"{_seed_text(summary)})")
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump(summary, f, indent=2)
  return 0


def _seed_text(summary: dict) -> str:
  """'report seeds 1500003..1500102' and the like, for the printed summary."""
  seeds = summary["seeds"]
  span = f"{seeds[0]}..{seeds[-1]}" if seeds == list(range(seeds[0], seeds[0] + len(seeds))) else ",".join(map(str, seeds))
  note = {"report": ", disjoint from the checkpoint-selection seeds",
          "select": ", the checkpoint-selection seeds"}.get(summary["seed_set"], "")
  return f"{summary['seed_set']} seeds {span}{note}"


def _saved_algo() -> str:
  from lfa_jax import checkpoint as ckpt_lib
  try:
    return ckpt_lib.saved_algo(ckpt_lib.load_config_dict(_WORKDIR.value))
  except export.CheckpointError:
    return ckpt_lib.DEFAULT_ALGO  # load_agent below reports what is wrong with the workdir


def _load_agent():
  from lfa_jax import multiseed
  if _SEED_INDEX.value is not None:
    return multiseed.load_seed_agent(_WORKDIR.value, _SEED_INDEX.value, step=_STEP.value)
  if multiseed.is_multiseed_workdir(_WORKDIR.value):
    raise export.CheckpointError(f"{_WORKDIR.value} is a multi-seed workdir (seeds "
                                 f"{multiseed.read_seeds(_WORKDIR.value)}): pass --seed_index i")
  return export.load_agent(_WORKDIR.value, step=_STEP.value)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  _check_counts()
  _episode_seeds()
  algo = _saved_algo()
  if algo != "lfa":
    return _evaluate_baseline(algo)
  try:
    agent = _load_agent()
  except (export.CheckpointError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  seeds = _episode_seeds()
  seed_set = "explicit" if seeds else _SEED_SET.value
  seeds = seeds or agent.eval_seeds(_EPISODES.value, seed_set)
  summary = agent.evaluate(seeds, max_steps=_MAX_STEPS.value, video=_VIDEO.value, seed_set=seed_set,
                           policy=_POLICY.value)
  print(f"{agent.config.env_name} ({_POLICY.value} policy): return {summary['mean']:.1f} +- {summary['std']:.1f} "
        f"over {len(seeds)} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; source {agent.source}; "
        f"{_seed_text(summary)})")
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump(summary, f, indent=2)
  return 0


if __name__ == "__main__":
  cli.run(main)
