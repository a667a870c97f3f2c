"""What bin/plan.py and the bin/bench_*.py scripts share: the run-length plan of a config, printed.

`print_plan` is bin/plan.py (and bin/bench_learner.py --plan): the command line and this
machine first, then `lfa_jax.run.plan`'s measurements of the config's learner steps, acting calls
and envs, and the expected wall-clock of its Stage 1 and Stage 2.
"""

from __future__ import annotations

import sys
from typing import Optional, Sequence

from lfa_jax import hardware
from lfa_jax.run import plan


def print_plan(config, name: str, overrides: Sequence[str] = (), repeats: int = 2, envs: bool = True,
               eval_len: Optional[float] = None) -> None:
  """Measures and prints the plan of `config` (called `name` in the output) with the 'key=value' `overrides`.

  `repeats`: timed calls per measurement (median) after a warm-up; `envs`: measure the config's
  envs too (else rollouts are acting only); `eval_len`: agent steps per evaluation episode
  (default: the measured random-policy length).
  """
  print("command: python " + " ".join(sys.argv))
  for line in hardware.header_lines():
    print(line)
  config = plan.apply_overrides(config.copy_and_resolve_references(), list(overrides))
  print(f"config {name}" + (f" with {', '.join(overrides)}" if overrides else "") + "; measuring:", flush=True)
  timings = plan.measure(config, repeats=repeats, envs=envs, log=lambda s: print(s, flush=True))
  print()
  print(plan.report(config, timings, plan.estimate(config, timings, eval_len)))
