#!/usr/bin/env python
"""Representation health of a trained LFA agent, on held-out random-policy frames.

  python bin/health.py --workdir runs/tc --out health.json --grid grid.png
  python bin/health.py --workdir results/takecover --frames 2048

Prints KL (total), active units, the share of the mean-frame-to-perfect NLL gap that the
reconstruction closes (at z = mu and at a posterior sample), pixel R^2 and the predictor's
error against copying the latent (lfa_jax/analysis/health.py defines each). The grid shows frames,
their reconstructions, the next frames and the decoded predictions of them.
`lfa_jax.analysis.diagnose.workdir_health` does it.
"""

from absl import app, flags

from lfa_jax import cli
from lfa_jax.analysis import diagnose

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir or exported folder.", required=True)
_STEP = flags.DEFINE_integer("step", None, "Checkpoint to measure (default: best, else latest).")
_FRAMES = flags.DEFINE_integer("frames", 1024, "Held-out frames.")
_OUT = flags.DEFINE_string("out", None, "Write the figures here as JSON.")
_GRID = flags.DEFINE_string("grid", None, "Write a PNG grid of frames, reconstructions and predictions here.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  diagnose.workdir_health(_WORKDIR.value, _STEP.value, _FRAMES.value, _OUT.value, _GRID.value)
  return 0


if __name__ == "__main__":
  cli.run(main, user_errors=diagnose.USER_ERRORS)
