#!/usr/bin/env python
"""Stage 1 under several representation settings, side by side, on the same random frames.

Each setting is a list of config overrides applied to `--config`; every setting trains a
fresh VAE + predictor with `pretrain_step` for `--updates` batches of replay pairs drawn
from the same random-policy frames, and is measured on the same held-out frames
(`lfa_jax.agents.lfa_health`) every `--every` updates. Prints one table and writes JSON
(`lfa_jax.analysis.diagnose.stage1_levers`).

  python bin/rep_levers.py --config configs/experiment.py:takecover,cpu --updates 300 --every 100 \
      --setting base: --setting gauss:loss.recon=gaussian \
      --setting gauss_frame:loss.recon=gaussian,net.input_norm=frame --out levers.json
"""

import sys

from absl import app, flags

from lfa_jax import cli
from lfa_jax.analysis import diagnose

_CONFIG = cli.define_config_flag(required=False)
_SETTING = flags.DEFINE_multi_string("setting", ["base:"], "name:key=value,key=value overrides of one setting.")
_UPDATES = flags.DEFINE_integer("updates", 300, "Pre-training updates per setting.")
_EVERY = flags.DEFINE_integer("every", 100, "Measure health every this many updates.")
_TRAIN_FRAMES = flags.DEFINE_integer("train_frames", 10_000, "Random-policy frames to train on.")
_HELD_FRAMES = flags.DEFINE_integer("held_frames", 1024, "Held-out frames to measure on.")
_CACHE = flags.DEFINE_string("cache", None, "npz file caching the frames between invocations.")
_OUT = flags.DEFINE_string("out", None, "Write every measurement here as JSON.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  diagnose.stage1_levers(_CONFIG.value, _SETTING.value, _UPDATES.value, _EVERY.value, _TRAIN_FRAMES.value,
                         _HELD_FRAMES.value, _CACHE.value, _OUT.value, command=" ".join(sys.argv))
  return 0


if __name__ == "__main__":
  cli.run(main)
