"""The paper's ablations (Table 4) and baselines (Table 5): every variant of one experiment, all seeds of a variant in one process.

A variant is one of LFA's (joint, nodp, rnn_pred, fixedrep) or a frame-stack baseline
(ppo_stack, sac_stack): the base config is always the LFA experiment, and a baseline runs on it
through `lfa_jax.config.baseline_config` (same env, seeds, budget and evaluation, a 4-frame
stack, no Stage 1), so every row of a table shares the same overrides.

Variants run one after another; the seeds of a variant train together in one training
loop (`lfa_jax.run.loop`). Folder layout under the root:

    ablate.json          env, seeds, the variants asked for so far and each one's summary
    <variant>/           one variant: a training workdir (`lfa_jax.run.layout`) of all its seeds

Running again resumes: finished variants are skipped, an interrupted one continues from its
latest checkpoint. `lfa_jax.analysis.report` reads the folder.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from lfa_jax.errors import UsageError
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax import config as config_lib
from lfa_jax.run import grid
from lfa_jax.run import layout
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib

ABLATE_FILE = "ablate.json"
STOP_STAGES = ("collect", "pretrain")  # LFA's stages that --stop_after can name


def parse_variants(names) -> list[str]:
  """The variant names, checked before anything trains: unknown or repeated names are errors."""
  names = [n.strip() for n in names if n.strip()]
  if not names:
    raise UsageError("--variants is empty")
  dupes = sorted({n for n in names if names.count(n) > 1})
  if dupes:
    raise UsageError(f"variant(s) {dupes} given twice in --variants")
  for n in names:
    if n not in config_lib.BASELINES and n not in config_lib.VARIANTS:
      raise UsageError(f"unknown variant {n!r}; expected one of {config_lib.VARIANTS}, "
                       f"or a baseline {config_lib.BASELINES}")
  return names


def variant_config(base, variant: str):
  """The config of one row: an LFA variant of `base`, or a baseline on `base`'s experiment."""
  if base.algo != "lfa":
    raise UsageError(f"--config must be an LFA experiment (algo 'lfa'), got algo {base.algo!r}; baselines are "
                     f"variants here: --variants ppo_stack,sac_stack with the LFA config they compare against")
  if variant in config_lib.BASELINES:
    return config_lib.baseline_config(base, variant)
  c = base.copy_and_resolve_references()
  with c.unlocked():
    c.variant = variant
  return config_lib.validate(c)


def train_variant(make_agent, config, variant: str, seeds, workdir: Path, progress: bool, seed_exec,
                  stop_after: Optional[str] = None) -> dict:
  # A baseline has one stage: stop_after names LFA's stages and leaves a baseline to run on.
  stop = stop_after if config.algo == "lfa" else None
  return loop.train(make_agent, config, str(workdir), seeds, progress=progress, seed_exec=seed_exec, stop_after=stop)


def finished(workdir: Path, config) -> bool:
  """Whether the variant folder holds a run that reached the config's train.total_steps."""
  s = layout.read_summary(workdir)
  if s is None:
    return False
  return s["stage"] == loop.DONE and int(s["env_steps"]) >= int(config.train.total_steps)


def run(make_agent, base, variants: Sequence[str], seeds: Sequence, workdir, progress: bool = True,
        seed_exec: Optional[str] = None, stop_after: Optional[str] = None, grid_options=None) -> int:
  """Trains every variant of `base` on `seeds` under `workdir` (module docstring); returns the exit status.

  Bad variants, seeds or configs raise ValueError before anything trains (a variant's training
  error is raised with its name in front). `stop_after`: an LFA stage ('collect', 'pretrain');
  an LFA variant stops when it ends (the baselines, which have no such stage, are not stopped).
  Returns 1 when a signal or `stop_after` stopped a variant, else 0. `make_agent`: the agent
  factory every variant trains with (`lfa_jax.agents.make_agent`, passed in by bin/ablate.py).

  `grid_options` (`lfa_jax.run.grid.Options`): the variants (or their seeds) run as Ray tasks instead,
  into the same folders (`run_grid`).
  """
  if stop_after is not None and stop_after not in STOP_STAGES:
    raise UsageError(f"stop_after must be one of {STOP_STAGES} (LFA's stages before the last), got {stop_after!r}")
  variants = parse_variants(variants)
  seeds = seeds_lib.check_seeds(seeds)
  configs = {v: variant_config(base, v) for v in variants}
  root = Path(workdir)
  root.mkdir(parents=True, exist_ok=True)
  record_path = root / ABLATE_FILE
  record = json.loads(record_path.read_text()) if record_path.exists() else {}
  record.update({"env_name": base.env_name, "seeds": seeds})
  record["variants"] = list(dict.fromkeys(record.get("variants", []) + variants))
  results = record.setdefault("results", {})
  if grid_options is not None:
    return run_grid(make_agent, configs, seeds, root, record, grid_options, seed_exec, stop_after)
  for variant in variants:
    config = configs[variant]
    folder = root / variant
    if finished(folder, config):
      print(f"{variant}: finished earlier ({folder / layout.SUMMARY_FILE}); skipping")
      results[variant] = json.loads((folder / layout.SUMMARY_FILE).read_text())
      continue
    print(f"{variant}: seeds {seeds} in {folder}", flush=True)
    tick = time.perf_counter()
    try:
      summary = train_variant(make_agent, config, variant, seeds, folder, progress, seed_exec, stop_after)
    except ckpt_lib.CheckpointError as e:
      raise ckpt_lib.CheckpointError(f"{variant}: {e}") from e
    except ValueError as e:
      raise UsageError(f"{variant}: {e}") from e
    summary["process_wall_s"] = time.perf_counter() - tick
    results[variant] = summary
    ckpt_lib.write_json_atomic(record_path, record, default=str)
    print(f"{variant}: {summary['env_steps']} steps per seed, wall {summary['wall_s']:.0f} s, "
          f"last eval {summary['last_eval']}", flush=True)
    if summary.get("stopped"):
      why = f"after stage {summary['stopped_after']}" if summary.get("stopped_after") else "by a signal"
      print(f"{variant}: stopped {why}; run the same command again to resume"
            + (" (without --stop_after to go on past that stage)" if summary.get("stopped_after") else ""),
            file=sys.stderr)
      return 1
  ckpt_lib.write_json_atomic(record_path, record, default=str)
  print(f"done: python bin/report.py {root}")
  return 0


def run_grid(make_agent, configs: dict, seeds: list, root: Path, record: dict, options, seed_exec: Optional[str],
             stop_after: Optional[str]) -> int:
  """`run` on Ray (`lfa_jax.run.grid`): each unfinished variant's seeds, or each seed, one task; the same
  folders, ablate.json included (each variant's summary as it completes). Returns the grid's exit status."""
  record_path = root / ABLATE_FILE
  runs = []
  for variant, config in configs.items():
    folder = root / variant
    if finished(folder, config):
      print(f"{variant}: finished earlier ({folder / layout.SUMMARY_FILE}); skipping")
      record["results"][variant] = json.loads((folder / layout.SUMMARY_FILE).read_text())
      continue
    stop = stop_after if config.algo == "lfa" else None  # a baseline has no such stage
    runs.append(grid.plan_run(variant, config, seeds, folder, options.group_seeds, seed_exec, stop))
  root.mkdir(parents=True, exist_ok=True)
  ckpt_lib.write_json_atomic(record_path, record, default=str)

  def done(run, summary):
    record["results"][run.name] = summary
    ckpt_lib.write_json_atomic(record_path, record, default=str)
  status = grid.run(make_agent, runs, options, on_done=done) if runs else 0
  if status == 0:
    print(f"done: python bin/report.py {root}")
  return status
