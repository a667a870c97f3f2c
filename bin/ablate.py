#!/usr/bin/env python
"""The paper's ablations (Table 4): every variant, all seeds of a variant in one process.

  python bin/ablate.py --config configs/takecover_cpu.py --variants joint,nodp,rnn_pred,fixedrep \\
      --seeds 0,42,123,456,789 --workdir runs/ablate
  python bin/report.py runs/ablate

Variants run one after another; the seeds of a variant train together (`lfa_jax.multiseed`),
with the seed axis run as `--seed_exec` (default: the config's train.seed_exec, 'auto' = loop
on CPU, vmap on a GPU). Each variant has its own workdir `<workdir>/<variant>/` with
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

from lfa_jax import checkpoint as ckpt_lib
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
    multiseed.check_variant(n)
  return names


def variant_config(base, variant: str):
  c = base.copy_and_resolve_references()
  with c.unlocked():
    c.variant = variant
  return config_lib.validate(c)


def _finished(workdir: Path, config) -> bool:
  path = workdir / multiseed.SUMMARY_FILE
  if not path.exists():
    return False
  s = json.loads(path.read_text())
  return s.get("stage") == "joint" and int(s.get("env_steps", 0)) >= int(config.train.total_steps)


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
  for variant in variants:
    config = variant_config(base, variant)
    workdir = root / variant
    if _finished(workdir, config):
      print(f"{variant}: finished earlier ({workdir / multiseed.SUMMARY_FILE}); skipping")
      results[variant] = json.loads((workdir / multiseed.SUMMARY_FILE).read_text())
      continue
    print(f"{variant}: seeds {seeds} in {workdir}", flush=True)
    tick = time.perf_counter()
    try:
      summary = multiseed.train(config, seeds, str(workdir), progress=_PROGRESS.value, seed_exec=_SEED_EXEC.value)
    except ckpt_lib.CheckpointError as e:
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
  app.run(main)
