#!/usr/bin/env python
"""Two evaluation files of `bin/evaluate.py`, compared episode by episode on their shared seeds.

  python scripts/paired_eval.py results/takecover/kl_run/eval_100_final.json \
      results/takecover/epochs20_run/eval_100_final.json

Prints each file's mean return, then the mean difference A - B over the episodes with the same
episode seed, its standard error and 95% t interval, the paired t-test's p-value and the
correlation of the two returns. Two files whose episodes share no seed, or that were evaluated
differently (policy, environment, episode cap), are an error: their episodes are not pairs.
"""

import argparse
import json
import sys

import numpy as np

from lfa_jax.analysis import stats
from lfa_jax.run import layout

# How an evaluation was made, apart from how many episodes it has: the pairs need these equal.
PROTOCOL_FIELDS = ("policy", "max_steps", "algo", "env")


def load(path: str) -> dict:
  try:
    with open(path) as f:
      doc = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise SystemExit(f"error: cannot read evaluation file {path}: {e}")
  if not isinstance(doc.get("seeds"), list) or not isinstance(doc.get("returns"), list) \
      or len(doc["seeds"]) != len(doc["returns"]):
    raise SystemExit(f"error: {path} is not an evaluation file of bin/evaluate.py (it needs 'seeds' and "
                     f"'returns' lists of one length)")
  return doc


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("a", help="evaluation JSON written by bin/evaluate.py --out")
  parser.add_argument("b", help="the evaluation JSON to compare it with")
  args = parser.parse_args()
  a, b = load(args.a), load(args.b)
  diff = {k: v for k, v in layout.protocol_diff(a, b).items() if k in PROTOCOL_FIELDS}
  if diff:
    raise SystemExit(f"error: {args.a} and {args.b} were evaluated differently ({diff}); their episodes "
                     f"are not pairs")
  ra, rb = dict(zip(a["seeds"], a["returns"])), dict(zip(b["seeds"], b["returns"]))
  shared = [s for s in a["seeds"] if s in rb]
  if len(shared) < 2:
    raise SystemExit(f"error: {args.a} and {args.b} share {len(shared)} episode seeds; a paired comparison "
                     f"needs at least 2")
  x = np.array([ra[s] for s in shared], np.float64)
  y = np.array([rb[s] for s in shared], np.float64)
  test = stats.paired_test(x, y)
  se = float((x - y).std(ddof=1) / np.sqrt(len(shared)))
  print(f"A {args.a}: mean {x.mean():.1f} over the shared seeds")
  print(f"B {args.b}: mean {y.mean():.1f} over the shared seeds")
  print(f"A - B over {test.n} shared episode seeds: {test.mean_diff:.1f} (standard error {se:.1f}; "
        f"95% interval [{test.ci_low:.1f}, {test.ci_high:.1f}]; paired t = {test.t:.2f}, p = {test.p:.3g}); "
        f"correlation {np.corrcoef(x, y)[0, 1]:.2f}")


if __name__ == "__main__":
  sys.exit(main())
