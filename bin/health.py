#!/usr/bin/env python
"""Representation health of a trained LFA agent, on held-out random-policy frames.

  python bin/health.py --workdir runs/tc --out health.json --grid grid.png
  python bin/health.py --workdir results/takecover --frames 2048
  python bin/health.py --workdir results/takecover --ceiling_steps 3000

With --ceiling_steps, also fits fresh one-frame and two-frame predictors on the frozen
encoder (lfa_jax/analysis/ceiling.py): how low the predictor's error against copying can go
for this encoder and environment.

Prints KL (total), active units, the share of the mean-frame-to-perfect NLL gap that the
reconstruction closes (at z = mu and at a posterior sample), pixel R^2 and the predictor's
error against copying the latent (lfa_jax/agents/lfa_health.py defines each). The grid shows frames,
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
_CEILING_STEPS = flags.DEFINE_integer("ceiling_steps", 0, "Fit fresh predictors on the frozen encoder for this "
                                      "many Adam steps (0: skip).")
_CEILING_FRAMES = flags.DEFINE_integer("ceiling_frames", 10_000, "Random-policy frames of the training seeds to "
                                       "fit them on.")
_GRID = flags.DEFINE_string("grid", None, "Write a PNG grid of frames, reconstructions and predictions here.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  diagnose.workdir_health(_WORKDIR.value, _STEP.value, _FRAMES.value, _OUT.value, _GRID.value,
                          _CEILING_STEPS.value, _CEILING_FRAMES.value)
  return 0


if __name__ == "__main__":
  cli.run(main, user_errors=diagnose.USER_ERRORS)
