#!/usr/bin/env python
"""Expected wall-clock of a config's Stage 1 and Stage 2 on this machine (lfa_jax.run.plan).

  python bin/plan.py --config configs/experiment.py:takecover,cpu
  python bin/plan.py --config configs/experiment.py:takecover,cpu --set train.rep_every=100 --repeats 2

Measures one pretrain_step, representation_update, ppo_update and acting call at the
config's sizes, and a random chunk and a policy rollout through the config's envs, then
sums them over the config's schedule. For a ppo_stack config (e.g.
configs/experiment.py:takecover,cpu,ppo_stack) it measures that baseline's PPO update on frame
stacks and its acting calls instead. `bin/bench_learner.py --plan` runs the same
(`lfa_jax.run.bench.print_plan`).
"""

import logging

from absl import app, flags

from lfa_jax.run import bench
from lfa_jax import agents
from lfa_jax import cli

_CONFIG = cli.define_config_flag(required=False)
_SET = flags.DEFINE_multi_string("set", [], "Config override KEY=VALUE, repeatable (as --config.KEY=VALUE).")
_REPEATS = flags.DEFINE_integer("repeats", 2, "Timed calls per measurement (median), after a warm-up.")
_NO_ENVS = flags.DEFINE_bool("no_envs", False, "Skip the env measurements (rollouts: acting only).")
_EVAL_LEN = flags.DEFINE_float("eval_len", None,
                               "Agent steps per evaluation episode (default: the measured random-policy length).")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  logging.basicConfig(level=logging.WARNING)
  bench.print_plan(agents, _CONFIG.value, cli.config_file(), _SET.value, _REPEATS.value, not _NO_ENVS.value,
                   _EVAL_LEN.value)
  return 0


if __name__ == "__main__":
  cli.run(main)
