#!/usr/bin/env python
"""Evaluate a trained agent with the deterministic policy.

  python bin/evaluate.py --workdir runs/takecover --episodes 100 --out eval.json
  python bin/evaluate.py --workdir results/takecover --video takecover.mp4
  python bin/evaluate.py --workdir runs/ablate/joint --seed_index 2   # one seed of a multi-seed run
  python bin/evaluate.py --workdir runs/ablate/joint --all_seeds --episodes 100 --policy greedy
      # every seed's final params -> runs/ablate/joint/final_eval/greedy_100_dev.json (bin/report.py --returns)
  python bin/evaluate.py --workdir results/takecover/headline --all_seeds --episodes 100 --seed_set report
      # a frozen preset's final figure, on the fresh 'report' episodes (docs/protocol.md)

Needs only the workdir: its config.json and checkpoints/ (or params/, the exported
params without optimiser state; see `lfa_jax.run.export`). Seeds default to the run's
'dev' set (--seed_set), the episodes every tuning decision is made on. 'report' holds fresh
episodes for the final figure of a frozen preset and must be asked for; 'select' holds those
on which the in-training evaluations chose the best checkpoint (docs/protocol.md). No set
overlaps another or the training seeds; the printed line and the --out JSON (seed_set,
seed_set_version, seeds) say which set was used. `lfa_jax.run.evaluate` does it.

--all_seeds evaluates every seed of the workdir with its final params (the latest checkpoint,
not the best), each on its own --episodes seeds of --seed_set, and writes
<workdir>/final_eval/<policy>_<episodes>_<seed_set>.json (or --out): per training seed its checkpoint,
episode seeds, returns and mean. --policy random uses the same episode seeds. It cannot be
combined with --seed_index, --step, --seeds or --video.
"""

from absl import app, flags

from lfa_jax import agents
from lfa_jax import cli
from lfa_jax.run import evaluate, layout

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir, or a folder written by export.", required=True)
_STEP = flags.DEFINE_integer("step", None, "Checkpoint number (default: the best by eval return, else the latest).")
_EPISODES = flags.DEFINE_integer("episodes", 10, "Number of episodes.")
_SEEDS = flags.DEFINE_list("seeds", None, "Explicit episode seeds (overrides --episodes and --seed_set).")
_SEED_SET = flags.DEFINE_enum("seed_set", evaluate.DEFAULT_SEED_SET, list(evaluate.SEED_SETS),
                              "Episodes to evaluate on: 'dev' (the default; every tuning decision is made on these), "
                              "'report' (fresh episodes, for the final claims of a frozen preset only: choose nothing "
                              "by looking at them) or 'select' (those the in-training evaluations, and so the best "
                              "checkpoint, used). See docs/protocol.md.")
_POLICY = flags.DEFINE_enum("policy", "greedy", list(evaluate.POLICIES),
                            "Act on the policy's mode (argmax / mean), sample it (no exploration noise), or act uniformly at "
                            "random on the same env and seeds (the floor).")
_OUT = flags.DEFINE_string("out", None, "Write the returns and summary as JSON here.")
_VIDEO = flags.DEFINE_string("video", None, "Record episode 0 as an mp4: frame | reconstruction | predicted next frame.")
_MAX_STEPS = flags.DEFINE_integer("max_steps", 100_000, "Step cap per episode.")
_SEED_INDEX = flags.DEFINE_integer("seed_index", None, "Multi-seed workdir (bin/ablate.py): evaluate the seed at "
                                   "this position of its seeds.json alone.")
_ALL_SEEDS = flags.DEFINE_bool("all_seeds", False, "Evaluate every seed of the workdir with its final params (latest "
                               "checkpoint) and write <workdir>/final_eval/<policy>_<episodes>_<seed_set>.json "
                               "(or --out), which bin/report.py --returns reads. Not with --seed_index, --step, "
                               "--seeds, --video.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _OUT.value:
    layout.check_out_file(_OUT.value)  # before any episode runs, so a bad path loses no evaluation
  seeds = cli.int_list(_SEEDS)
  evaluate.check_arguments(_EPISODES.value, _MAX_STEPS.value, seeds, _SEED_SET.value, _ALL_SEEDS.value, _STEP.value,
                           _SEED_INDEX.value, _VIDEO.value)
  workdir = layout.Workdir.open(_WORKDIR.value)  # its config.json and seeds.json, read once for everything below
  evaluate.evaluate_workdir(agents, workdir, _STEP.value, _EPISODES.value, seeds, _SEED_SET.value,
                            _POLICY.value, _OUT.value, _VIDEO.value, _MAX_STEPS.value, _SEED_INDEX.value,
                            all_seeds=_ALL_SEEDS.value)
  return 0


if __name__ == "__main__":
  cli.run(main)
