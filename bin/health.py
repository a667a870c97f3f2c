#!/usr/bin/env python
"""Representation health of a trained LFA agent, on held-out random-policy frames.

  python bin/health.py --workdir runs/tc --out health.json --grid grid.png
  python bin/health.py --workdir results/takecover --frames 2048

Prints KL (total), active units, the share of the mean-frame-to-perfect NLL gap that the
reconstruction closes (at z = mu and at a posterior sample), pixel R^2 and the predictor's
error against copying the latent (lfa_jax/health.py defines each). The grid shows frames,
their reconstructions, the next frames and the decoded predictions of them.
"""

import json
import sys

from absl import app, flags

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir or exported folder.", required=True)
_STEP = flags.DEFINE_integer("step", None, "Checkpoint to measure (default: best, else latest).")
_FRAMES = flags.DEFINE_integer("frames", 1024, "Held-out frames.")
_OUT = flags.DEFINE_string("out", None, "Write the figures here as JSON.")
_GRID = flags.DEFINE_string("grid", None, "Write a PNG grid of frames, reconstructions and predictions here.")

SUMMARY = ("kl_total", "active_units", "gap_closed_mu", "gap_closed_sample", "pixel_r2_mu", "pixel_r2_sample",
           "pred_vs_copy", "nll_mean_frame", "nll_floor", "nll_recon_mu", "nll_recon_sample")


def main(argv):
  del argv
  from lfa_jax import health
  from lfa_jax.checkpoint import CheckpointError
  if _FRAMES.value < 2:
    print(f"error: --frames must be >= 2, got {_FRAMES.value}", file=sys.stderr)
    return 2
  try:
    figures, params, held = health.report(_WORKDIR.value, _STEP.value, _FRAMES.value)
    if _GRID.value:
      health.write_grid(params, held, _GRID.value)
  except (health.HealthError, CheckpointError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{figures['source']}: {figures['frames']} held-out frames of {figures['env']}")
  for k in SUMMARY:
    v = figures[k]
    print(f"  {k:18s} {v if v is None or isinstance(v, int) else round(v, 4)}")
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump(figures, f, indent=1)
    print(f"wrote {_OUT.value}")
  if _GRID.value:
    print(f"wrote {_GRID.value}")
  return 0


if __name__ == "__main__":
  app.run(lambda argv: sys.exit(main(argv)))
