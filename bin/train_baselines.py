#!/usr/bin/env python
"""Train a frame-stack baseline (config algo ppo_stack or sac_stack) for several seeds, one after another.

  python bin/train_baselines.py --config configs/takecover_ppo_stack_cpu.py \\
      --seeds 0,42,123,456,789 --workdir runs/baselines/takecover_ppo_stack
  python bin/report.py runs/ablate --variants joint,ppo_stack,sac_stack   # with the workdirs side by side,
                                                  # e.g. --workdir runs/ablate/ppo_stack here

Each seed gets a full workdir `<workdir>/seed_<s>/` (evaluate one with bin/evaluate.py); the
folder also gets config.json and summary.json (seeds, total_steps, wall_s), the layout of a
bin/ablate.py variant folder that bin/report.py reads. Running the same command again resumes. Config overrides apply to every seed: `--config.train.total_steps=50000`.
"""

import json
from pathlib import Path

import jax

from absl import app, flags, logging
from ml_collections import config_flags

from lfa_jax import baselines
from lfa_jax import checkpoint as ckpt_lib

_CONFIG = config_flags.DEFINE_config_file("config", None, "Baseline config (configs/*_stack*.py).", lock_config=True)
_SEEDS = flags.DEFINE_list("seeds", ["0", "42", "123", "456", "789"], "Seeds, trained in this order.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Parent folder: one seed_<s>/ workdir per seed.")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  logging.set_verbosity(logging.INFO)
  if _CONFIG.value.algo not in baselines.BASELINES:
    raise app.UsageError(f"config algo is {_CONFIG.value.algo!r}; this script trains {baselines.BASELINES} "
                         f"(LFA variants: bin/ablate.py)")
  seeds = [int(s) for s in _SEEDS.value]
  ckpt_lib.write_config(_WORKDIR.value, _CONFIG.value)  # refuses a folder of another algo or config
  summaries = baselines.train_seeds(_CONFIG.value, seeds, _WORKDIR.value, _PROGRESS.value)
  # The fields bin/report.py reads from a variant folder (pass --variants to include this one).
  summary = {"algo": _CONFIG.value.algo, "seeds": seeds, "total_steps": int(_CONFIG.value.train.total_steps),
             "wall_s": sum(float(v["wall_s"]) for v in summaries.values()), "seed_exec": "loop",
             "backend": jax.default_backend(), "runs": summaries}
  (Path(_WORKDIR.value) / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
  for s, summary in summaries.items():
    print(f"seed {s}: " + ", ".join(f"{k} {round(v, 3) if isinstance(v, float) else v}" for k, v in summary.items()))


if __name__ == "__main__":
  app.run(main)
