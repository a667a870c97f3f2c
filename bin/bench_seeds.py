#!/usr/bin/env python
"""Seeds in one process vs separate runs: wall-clock per 10,000 env steps, its ratios and where it goes.

  python bin/bench_seeds.py --config configs/experiment.py:takecover,cpu --steps 20000 \\
      --set train.pretrain_steps=10000 --set train.pretrain_epochs=1
  python bin/bench_seeds.py --config configs/experiment.py:smoke --steps 1024 --seeds 0,1 \\
      --set train.pretrain_steps=512 --set train.pretrain_epochs=1          # a smoke test
  python bin/bench_seeds.py --config configs/experiment.py:takecover,cpu,ppo_stack --steps 4096 --seeds 0,1,2
                                          # a baseline: lockstep seeds (vmap, map) vs a loop

One run measures, each in a fresh child process (the parent times it, so process start,
imports and XLA compiles are included, as a user pays them):

  * N seeds in one training loop (`lfa_jax.run.loop`, a leading seed axis) under each --execs choice;
  * N seeds run one after another as separate single-seed processes;
  * 1 seed alone: the first of those separate runs.

Every run trains --steps env steps per seed (train.total_steps; Stage 1 included) and
evaluates at its end. "s / 10k" is the wall-clock to advance every seed of the setting by
10,000 steps. Where the time goes, from the runs' metrics.jsonl: env (actor blocked on the
environments, Stage 2), actor (act_fn calls and host copies, Stage 2), learner (PPO +
representation updates + pre-training epochs; in one process these are the one call for
all seeds) and other (the rest: start-up, compiles, Stage 1 collection, evaluation,
checkpoints, replay); for the baselines env is ppo_stack's collection (envs and acting) and
learner their updates. Goals (issue 6): N seeds in one process <= 0.9x N separate runs on
CPU; < 2x one seed on a GPU.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from absl import app, flags

from lfa_jax import cli

HERE = Path(__file__).resolve()

_CONFIG = cli.define_config_flag(required=False)
_SEEDS = flags.DEFINE_list("seeds", ["0", "42", "123", "456", "789"], "Seeds of every setting.")
_STEPS = flags.DEFINE_integer("steps", 20_000, "Env steps per seed (train.total_steps).")
_SET = flags.DEFINE_multi_string("set", [], "Config override KEY=VALUE, repeatable (as --config.KEY=VALUE).")
_EXECS = flags.DEFINE_list("execs", ["vmap", "map", "loop"], "seed_exec choices to measure.")
_NO_SEPARATE = flags.DEFINE_bool("no_separate", False, "Skip the separate-process runs (and 1 seed alone).")
_WORKDIR = flags.DEFINE_string("workdir", "/tmp/lfa_bench_seeds", "Parent folder of the runs' workdirs.")
_OUT = flags.DEFINE_string("out", None, "Also write the results as JSON here.")
_CHILD = flags.DEFINE_string("child", None, "Internal: run as a child process of this kind (multi, single).")
_CHILD_WORKDIR = flags.DEFINE_string("child_workdir", None, "Internal: the child's workdir.")
_CHILD_EXEC = flags.DEFINE_string("child_exec", "loop", "Internal: the child's seed_exec.")


def make_config(config, steps: int, overrides):
  """`config` at `steps` env steps per seed, without tensorboard or periodic checkpoints, with the `overrides`."""
  from lfa_jax.run import plan
  c = config.copy_and_resolve_references()
  c.train.total_steps = int(steps)
  c.log.tensorboard = False
  c.log.checkpoint_every = 10 ** 12  # checkpoints at stage ends and the final evaluation only
  return plan.apply_overrides(c, list(overrides))


# ----------------------------------------------------------------------------- child processes


def child(kind: str, workdir: str, seeds, seed_exec: str) -> None:
  from lfa_jax.run import checkpoint as ckpt_lib
  from lfa_jax import agents
  from lfa_jax.run import loop
  config = ckpt_lib.load_config(Path(workdir) / "base")
  loop.train(agents.make_agent, config, workdir, seeds[:1] if kind == "single" else seeds, progress=False,
             seed_exec=seed_exec)


def _run_child(kind: str, workdir: Path, config, seeds, seed_exec: str = "loop") -> float:
  from lfa_jax.run import checkpoint as ckpt_lib
  workdir.mkdir(parents=True, exist_ok=True)
  ckpt_lib.write_config(workdir / "base", config)
  cmd = [sys.executable, str(HERE), "--child", kind, "--child_workdir", str(workdir),
         "--seeds", ",".join(map(str, seeds)), "--child_exec", seed_exec]
  tick = time.perf_counter()
  res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  wall = time.perf_counter() - tick
  if res.returncode:
    print(res.stdout[-4000:], file=sys.stderr)
    raise SystemExit(f"child {kind} {seed_exec} seeds {seeds} failed (rc {res.returncode})")
  return wall


def _split(metric_dirs, shared_learner: bool) -> dict:
  """env / actor / learner seconds summed from the runs' metrics.jsonl."""
  from lfa_jax.run import metrics as metrics_lib
  out = {"env": 0.0, "actor": 0.0, "learner": 0.0}
  for i, d in enumerate(metric_dirs):
    for r in metrics_lib.read_metrics(d):
      out["env"] += float(r.get("time/env_s", 0.0)) + float(r.get("time/collect_s", 0.0))  # ppo_stack: env + act
      out["actor"] += float(r.get("time/act_s", 0.0))
      if i == 0 or not shared_learner:  # one process: one learner call for all seeds, logged by each
        out["learner"] += sum(float(r.get(k, 0.0)) for k in ("time/ppo_s", "time/rep_s", "pretrain/epoch_s",
                                                             "time/update_s"))
  return out


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from lfa_jax.run import seeds as seeds_lib
  seeds = seeds_lib.check_seeds(_SEEDS.value)
  if _CHILD.value:
    child(_CHILD.value, _CHILD_WORKDIR.value, seeds, _CHILD_EXEC.value)
    return 0
  return measure(_CONFIG.value, cli.config_file(), seeds, _STEPS.value, _SET.value, _EXECS.value,
                 not _NO_SEPARATE.value, _WORKDIR.value, _OUT.value)


def measure(base, config_name: str, seeds, steps: int, overrides, execs, separate: bool, workdir: str,
            out) -> int:
  """Runs every setting in a child process and prints the table (module docstring); `out` gets it as JSON."""
  from lfa_jax.run import seeds as seeds_lib
  execs = [e for e in execs if e]
  for e in execs:
    seeds_lib.resolve_seed_exec(e)
  config = make_config(base, steps, overrides)
  root = Path(workdir) / time.strftime("%Y%m%d-%H%M%S")
  import jax
  from lfa_jax import hardware
  print("\n".join(hardware.header_lines()))
  print(f"config {config_name} ({config.env_name}, {config.algo if config.algo != 'lfa' else config.variant}), {steps} steps per seed, seeds {seeds}, "
        f"backend {jax.default_backend()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; workdirs {root}",
        flush=True)
  n = len(seeds)
  rows = {}
  for e in execs:
    wd = root / f"multi_{e}"
    wall = _run_child("multi", wd, config, seeds, e)
    rows[f"{n} seeds, one process, {e}"] = {"wall_s": wall, "seed_steps": steps,
                                          **_split([wd / f"seed_{s}" for s in seeds], True)}
    print(f"  {n} seeds {e}: {wall:.1f} s", flush=True)
  if separate:
    walls, splits = [], []
    for s in seeds:
      wd = root / f"single_{s}"
      walls.append(_run_child("single", wd, config, [s]))
      splits.append(_split([wd], False))
      print(f"  seed {s} alone: {walls[-1]:.1f} s", flush=True)
    rows["1 seed alone"] = {"wall_s": walls[0], "seed_steps": steps, **splits[0]}
    rows[f"{n} seeds, separate processes"] = {"wall_s": float(sum(walls)), "seed_steps": steps,
                                              **{k: sum(sp[k] for sp in splits) for k in splits[0]}}
  sep = rows.get(f"{n} seeds, separate processes", {}).get("wall_s")
  one = rows.get("1 seed alone", {}).get("wall_s")
  print(f"\nwall-clock per 10,000 env steps of every seed ({steps} steps per seed, compiles included)")
  print(f"{'setting':34s} {'wall s':>8s} {'s/10k':>8s} {'/separate':>9s} {'/1 seed':>8s} "
        f"{'env':>6s} {'actor':>6s} {'learner':>7s} {'other':>6s}")
  for name, r in rows.items():
    per10k = r["wall_s"] * 10_000 / r["seed_steps"]
    other = max(r["wall_s"] - r["env"] - r["actor"] - r["learner"], 0.0)
    pct = lambda x: f"{100 * x / r['wall_s']:5.1f}%"
    r.update({"s_per_10k": per10k, "other": other, "vs_separate": r["wall_s"] / sep if sep else None,
              "vs_one_seed": r["wall_s"] / one if one else None})
    ratio = lambda x: f"{x:.2f}x" if x else "-"
    print(f"{name:34s} {r['wall_s']:8.1f} {per10k:8.1f} {ratio(r['vs_separate']):>9s} {ratio(r['vs_one_seed']):>8s} "
          f"{pct(r['env'])} {pct(r['actor'])} {pct(r['learner']):>7s} {pct(other)}")
  if out:
    Path(out).write_text(json.dumps({"config": config_name, "steps": steps, "seeds": seeds, "overrides": list(overrides),
                                       "backend": jax.default_backend(), "machine": hardware.describe(),
                                       "rows": rows}, indent=2))
  return 0


if __name__ == "__main__":
  cli.run(main)
