#!/usr/bin/env python
"""Expected wall-clock of a config's Stage 1 and Stage 2 on this machine (lfa_jax.plan).

  python bin/plan.py --config configs/takecover_cpu.py
  python bin/plan.py --config configs/takecover_cpu.py --set train.rep_every=100 --repeats 2

Measures one pretrain_step, representation_update, ppo_update and acting call at the
config's sizes, and a random chunk and a policy rollout through the config's envs, then
sums them over the config's schedule. `bin/bench_learner.py --plan` runs the same.
"""

import argparse
import logging
import sys

from lfa_jax import config as config_lib
from lfa_jax import hardware
from lfa_jax import plan


def parser(p=None):
  p = p or argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--config", default="configs/takecover_cpu.py", help="a config file or the name of one under configs/")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable")
  p.add_argument("--repeats", type=int, default=2, help="timed calls per measurement (median), after a warm-up")
  p.add_argument("--no_envs", action="store_true", help="skip the env measurements (rollouts: acting only)")
  p.add_argument("--eval_len", type=float, default=None,
                 help="agent steps per evaluation episode (default: the measured random-policy length)")
  return p


def run(a) -> None:
  print("command: python " + " ".join(sys.argv))
  for line in hardware.header_lines():
    print(line)
  config = plan.apply_overrides(config_lib.load_config_file(a.config), a.set)
  print(f"config {a.config}" + (f" with {', '.join(a.set)}" if a.set else "") + "; measuring:", flush=True)
  timings = plan.measure(config, repeats=a.repeats, envs=not a.no_envs, log=lambda s: print(s, flush=True))
  print()
  print(plan.report(config, timings, plan.estimate(config, timings, a.eval_len)))


def main(argv=None):
  logging.basicConfig(level=logging.WARNING)
  run(parser().parse_args(argv))


if __name__ == "__main__":
  main()
