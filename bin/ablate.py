#!/usr/bin/env python
"""The paper's ablations (Table 4) and baselines (Table 5): every variant, all seeds of a variant in one process.

  python bin/ablate.py --config configs/takecover_cpu.py --variants joint,nodp,rnn_pred,fixedrep \\
      --seeds 0,42,123,456,789 --workdir runs/ablate
  python bin/ablate.py --config configs/takecover_cpu.py --variants ppo_stack,sac_stack \\
      --seeds 0,42,123,456,789 --workdir runs/ablate
  python bin/report.py runs/ablate        # -> ablations.md (Table 4) and baselines.md (Table 5)

A variant is one of LFA's (joint, nodp, rnn_pred, fixedrep) or a frame-stack baseline
(ppo_stack, sac_stack): `--config` is always the LFA experiment, and a baseline runs on it
through `lfa_jax.config.baseline_config` (same env, seeds, budget and evaluation, a 4-frame
stack, no Stage 1), so every row of a table shares the overrides given here.

Variants run one after another; the seeds of a variant train together (`lfa_jax.multiseed`),
with the seed axis run as `--seed_exec` (default: the config's train.seed_exec, 'auto' = loop
on CPU, vmap on a GPU; with vmap or map a baseline's seeds step in lockstep and share one update over the seed axis, see
`lfa_jax.baselines.train_seeds`). Each variant has its own workdir `<workdir>/<variant>/` with
`seed_<s>/metrics.jsonl` per seed and `summary.json` (its wall-clock). Running the same
command again resumes: finished variants are skipped, an interrupted one continues from its
latest checkpoint. Config overrides apply to every variant: `--config.train.total_steps=50000`.
"""

import json
import sys
import time
from pathlib import Path

from absl import app, flags, logging
from ml_collections import config_flags

from lfa_jax import baselines
from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import cli
from lfa_jax import config as config_lib
from lfa_jax import multiseed

_CONFIG = config_flags.DEFINE_config_file("config", None, "Base experiment config (configs/*.py).", lock_config=True)
_VARIANTS = flags.DEFINE_list("variants", ["joint", "nodp", "rnn_pred", "fixedrep"], "Variants to train, in order.")
_SEEDS = flags.DEFINE_list("seeds", ["0", "42", "123", "456", "789"], "Seeds of every variant.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Parent folder: one subfolder per variant.")
_SEED_EXEC = flags.DEFINE_enum("seed_exec", None, list(config_lib.SEED_EXECS),
                               "How the seed axis runs (default: the config's train.seed_exec).")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar.")
flags.mark_flags_as_required(["config", "workdir"])

ABLATE_FILE = "ablate.json"


def parse_variants(names) -> list[str]:
  """The variant names, checked before anything trains: unknown or repeated names are errors."""
  names = [n.strip() for n in names if n.strip()]
  if not names:
    raise ValueError("--variants is empty")
  dupes = sorted({n for n in names if names.count(n) > 1})
  if dupes:
    raise ValueError(f"variant(s) {dupes} given twice in --variants")
  for n in names:
    if n not in config_lib.BASELINES:
      try:
        multiseed.check_variant(n)
      except ValueError as e:
        raise ValueError(f"{e}, or a baseline {config_lib.BASELINES}") from None
  return names


def variant_config(base, variant: str):
  """The config of one row: an LFA variant of `base`, or a baseline on `base`'s experiment."""
  if base.get("algo", "lfa") != "lfa":
    raise ValueError(f"--config must be an LFA experiment (algo 'lfa'), got algo {base.algo!r}; baselines are "
                     f"variants here: --variants ppo_stack,sac_stack with the LFA config they compare against")
  if variant in config_lib.BASELINES:
    return config_lib.baseline_config(base, variant)
  c = base.copy_and_resolve_references()
  with c.unlocked():
    c.variant = variant
  return config_lib.validate(c)


def train_variant(config, variant: str, seeds, workdir: Path, progress: bool, seed_exec) -> dict:
  if variant in config_lib.BASELINES:
    return baselines.train_seeds(config, seeds, str(workdir), progress, seed_exec=seed_exec)
  return multiseed.train(config, seeds, str(workdir), progress=progress, seed_exec=seed_exec)


def _finished(workdir: Path, config) -> bool:
  path = workdir / multiseed.SUMMARY_FILE
  if not path.exists():
    return False
  s = json.loads(path.read_text())
  # LFA's summary has a stage ("joint" once Stage 2 runs); a baseline's has none.
  return s.get("stage", "joint") == "joint" and int(s.get("env_steps", 0)) >= int(config.train.total_steps)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  logging.set_verbosity(logging.INFO)
  try:
    variants = parse_variants(_VARIANTS.value)
    seeds = multiseed.check_seeds(_SEEDS.value)
  except (ValueError, NotImplementedError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  base = _CONFIG.value
  root = Path(_WORKDIR.value)
  root.mkdir(parents=True, exist_ok=True)
  record_path = root / ABLATE_FILE
  record = json.loads(record_path.read_text()) if record_path.exists() else {}
  record.update({"env_name": base.env_name, "seeds": seeds})
  record["variants"] = list(dict.fromkeys(record.get("variants", []) + variants))
  results = record.setdefault("results", {})
  try:
    configs = {v: variant_config(base, v) for v in variants}
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  for variant in variants:
    config = configs[variant]
    workdir = root / variant
    if _finished(workdir, config):
      print(f"{variant}: finished earlier ({workdir / multiseed.SUMMARY_FILE}); skipping")
      results[variant] = json.loads((workdir / multiseed.SUMMARY_FILE).read_text())
      continue
    print(f"{variant}: seeds {seeds} in {workdir}", flush=True)
    tick = time.perf_counter()
    try:
      summary = train_variant(config, variant, seeds, workdir, _PROGRESS.value, _SEED_EXEC.value)
    except (ckpt_lib.CheckpointError, ValueError) as e:
      print(f"error: {variant}: {e}", file=sys.stderr)
      return 2
    summary["process_wall_s"] = time.perf_counter() - tick
    results[variant] = summary
    _write(record_path, record)
    print(f"{variant}: {summary['env_steps']} steps per seed, wall {summary['wall_s']:.0f} s, "
          f"last eval {summary['last_eval']}", flush=True)
    if summary.get("stopped"):
      print("stopped by a signal; run the same command again to resume", file=sys.stderr)
      return 1
  _write(record_path, record)
  print(f"done: python bin/report.py {root}")
  return 0


def _write(path: Path, obj) -> None:
  tmp = path.with_suffix(".json.tmp")
  tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
  tmp.replace(path)


if __name__ == "__main__":
  cli.run(main)
