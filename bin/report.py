#!/usr/bin/env python
"""The ablation report (paper Table 4, with the statistics of its section 5.2) from a bin/ablate.py folder.

  python bin/report.py runs/ablate                      # -> results/<env>/ablations.{md,csv,png}
  python bin/report.py runs/ablate --out results/takecover_gpu --allow_missing

Per variant: the final evaluation return of each seed (its last `eval/return_mean`, which the
trainer writes at train.total_steps), mean +- std (ddof=1) over seeds, the 95% t interval of
the mean, the IQM with a 95% stratified-bootstrap interval, and the variant's training
wall-clock (all its seeds in one process). Against `joint`: paired t-tests by seed with
Bonferroni correction over the variants compared, the 95% t interval of the mean
difference and Cohen's d (paired, d_z). See `lfa_jax.stats`.

A seed without a finished run (no metrics, or its last evaluation before train.total_steps)
is missing. The report then stops and names the missing seeds, unless --allow_missing, in
which case it reports the seeds present, says which are missing, and pairs only the seeds
both variants have.
"""

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from lfa_jax import metrics as metrics_lib
from lfa_jax import stats

KEY = "eval/return_mean"
REFERENCE = "joint"
ORDER = ("nodp", "rnn_pred", "fixedrep", "joint")  # the paper's row order
NAMES = {"joint": "Joint (LFA)", "nodp": "NoDP", "rnn_pred": "RNN-Pred", "fixedrep": "FixedRep"}
ENV_NAMES = {"takecover": "Take Cover", "carracing": "CarRacing", "defendline": "Defend Line", "toy": "Toy"}


def _json(path: Path):
  return json.loads(path.read_text()) if path.exists() else None


def load_variant(workdir: Path, seeds=None) -> dict:
  """Final returns and curves of one variant's seeds; lists the missing ones and why."""
  config = _json(workdir / "config.json") or {}
  summary = _json(workdir / "summary.json") or {}
  seeds_file = _json(workdir / "seeds.json") or {}
  expected = [int(s) for s in (seeds if seeds is not None else seeds_file.get("seeds", summary.get("seeds", [])))]
  total = int(summary.get("total_steps") or config.get("train", {}).get("total_steps", 0))
  finals, curves, missing = {}, {}, {}
  for s in expected:
    recs = [r for r in metrics_lib.read_metrics(workdir / f"seed_{s}") if KEY in r]
    if not recs:
      missing[s] = "no evaluation"
      continue
    if recs[-1]["step"] < total:
      missing[s] = f"unfinished (last evaluation at step {recs[-1]['step']} of {total})"
      continue
    finals[s] = float(recs[-1][KEY])
    curves[s] = (np.array([r["step"] for r in recs]), np.array([float(r[KEY]) for r in recs]))
  return {"name": workdir.name, "env_name": config.get("env_name"), "expected": expected, "finals": finals,
          "curves": curves, "missing": missing, "wall_s": summary.get("wall_s"), "total_steps": total,
          "seed_exec": summary.get("seed_exec"), "backend": summary.get("backend"),
          "eval_episodes": config.get("eval", {}).get("episodes")}


def _fmt(x, digits=1):
  return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _p(x):
  return "n/a" if not np.isfinite(x) else (f"{x:.2g}" if x < 0.001 else f"{x:.3f}")


def analyse(variants: dict, reps: int = 50_000) -> list[dict]:
  """One row per variant: description, IQM + CI, and the paired test against joint."""
  ref = variants.get(REFERENCE)
  compared = [v for v in variants if v != REFERENCE and ref is not None]
  rows = []
  for name in sorted(variants, key=lambda v: ORDER.index(v) if v in ORDER else len(ORDER)):
    v = variants[name]
    seeds = sorted(v["finals"])
    x = np.array([v["finals"][s] for s in seeds])
    d = stats.describe(x)
    lo, hi = stats.stratified_bootstrap_ci(x, reps=reps)
    row = {"variant": name, "n": d.n, "n_expected": len(v["expected"]), "mean": d.mean, "std": d.std,
           "ci_low": d.ci_low, "ci_high": d.ci_high, "iqm": stats.iqm(x), "iqm_low": lo, "iqm_high": hi,
           "time_h": v["wall_s"] / 3600 if v["wall_s"] else float("nan"),
           "missing": ", ".join(f"{s} ({why})" for s, why in v["missing"].items()),
           "seeds": " ".join(str(s) for s in seeds)}
    if name != REFERENCE and ref is not None:
      common = [s for s in seeds if s in ref["finals"]]
      t = stats.paired_test([v["finals"][s] for s in common], [ref["finals"][s] for s in common])
      row.update({"pairs": t.n, "diff": t.mean_diff, "diff_low": t.ci_low, "diff_high": t.ci_high, "t": t.t,
                  "p": t.p, "p_bonferroni": stats.bonferroni(t.p, len(compared)), "cohens_d": t.d})
    rows.append(row)
  return rows


def write_markdown(path: Path, rows, variants, env_name, root, reps: int) -> None:
  env = ENV_NAMES.get(env_name, env_name)
  ref = next((r for r in rows if r["variant"] == REFERENCE), None)
  m = len([r for r in rows if r["variant"] != REFERENCE])
  episodes = sorted({str(v["eval_episodes"]) for v in variants.values()})
  lines = [f"# Ablations on {env} (paper Table 4)", "",
           f"Source: `{root}` (bin/ablate.py). Final evaluation return per seed: its last `{KEY}`, "
           f"{'/'.join(episodes)}-episode deterministic evaluation at train.total_steps. Mean ± std (ddof=1) over seeds. "
           f"Time: wall-clock of the variant's run, all its seeds in one process.", ""]
  missing = [r for r in rows if r["missing"]]
  if missing:
    lines += ["**Missing seeds — these rows are over the seeds present only:**", ""]
    lines += [f"- {NAMES.get(r['variant'], r['variant'])}: {r['missing']}" for r in missing]
    lines += [""]
  lines += [f"| Variant | {env} | Time (h) |", "|---|---|---|"]
  for r in rows:
    n = f" (n={r['n']} of {r['n_expected']})" if r["n"] != r["n_expected"] else ""
    lines.append(f"| {NAMES.get(r['variant'], r['variant'])} | {_fmt(r['mean'])} ± {_fmt(r['std'])}{n} | "
                 f"{_fmt(r['time_h'], 2)} |")
  lines += ["", "## Statistics", "",
            f"95% t interval of the mean; IQM (25% trimmed mean) with a 95% percentile stratified-bootstrap "
            f"interval over seeds ({reps:,} resamples, numpy Generator(0)); against {NAMES[REFERENCE]}: paired "
            f"two-sided t-test by seed, p Bonferroni-corrected for the {m} comparison(s), 95% t interval of the "
            f"mean difference (variant − joint), Cohen's d_z = mean(diff) / std(diff).", "",
            "| Variant | n | Mean [95% CI] | IQM [95% bootstrap CI] | Diff vs joint [95% CI] | t | p | "
            "p (Bonferroni) | Cohen's d |", "|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    base = (f"| {NAMES.get(r['variant'], r['variant'])} | {r['n']} | {_fmt(r['mean'])} [{_fmt(r['ci_low'])}, "
            f"{_fmt(r['ci_high'])}] | {_fmt(r['iqm'])} [{_fmt(r['iqm_low'])}, {_fmt(r['iqm_high'])}] |")
    if "p" in r:
      base += (f" {_fmt(r['diff'])} [{_fmt(r['diff_low'])}, {_fmt(r['diff_high'])}] | {_fmt(r['t'], 2)} | "
               f"{_p(r['p'])} | {_p(r['p_bonferroni'])} | {_fmt(r['cohens_d'], 2)} |")
    else:
      base += " (reference) | | | | |"
    lines.append(base)
  lines += ["", "Per-seed final returns:", ""]
  for r in rows:
    v = variants[r["variant"]]
    lines.append(f"- {NAMES.get(r['variant'], r['variant'])}: " +
                 ", ".join(f"seed {s}: {v['finals'][s]:.1f}" for s in sorted(v["finals"])))
  info = {r["variant"]: (variants[r["variant"]]["seed_exec"], variants[r["variant"]]["backend"],
                         variants[r["variant"]]["total_steps"]) for r in rows}
  lines += ["", "Runs: " + "; ".join(f"{NAMES.get(k, k)}: {t} steps per seed, seed_exec {e} on {b}"
                                     for k, (e, b, t) in info.items()),
            "", "Learning curves: `ablations.png` (mean over seeds with a 95% t band)."]
  if ref is None:
    lines += ["", f"No `{REFERENCE}` variant: no tests against it."]
  path.write_text("\n".join(lines) + "\n")


CSV_FIELDS = ("variant", "n", "n_expected", "mean", "std", "ci_low", "ci_high", "iqm", "iqm_low", "iqm_high",
              "time_h", "pairs", "diff", "diff_low", "diff_high", "t", "p", "p_bonferroni", "cohens_d", "seeds",
              "missing")


def write_csv(path: Path, rows) -> None:
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, CSV_FIELDS)
    w.writeheader()
    for r in rows:
      w.writerow({k: r.get(k, "") for k in CSV_FIELDS})


def plot_curves(path: Path, variants, env_name) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(7, 4.2))
  for name in sorted(variants, key=lambda v: ORDER.index(v) if v in ORDER else len(ORDER)):
    curves = variants[name]["curves"]
    if not curves:
      continue
    common = sorted(set.intersection(*[set(s.tolist()) for s, _ in curves.values()]))
    grid = np.array([[vals[list(steps).index(c)] for c in common] for steps, vals in curves.values()])
    mean, half = stats.mean_band(grid)
    line, = ax.plot(common, mean, lw=2, label=f"{NAMES.get(name, name)} (n={len(curves)})")
    ax.fill_between(common, mean - half, mean + half, color=line.get_color(), alpha=0.15)
  ax.set_xlabel("environment steps (per seed)")
  ax.set_ylabel(f"{KEY} (deterministic)")
  ax.set_title(f"Ablations, {ENV_NAMES.get(env_name, env_name)}: mean over seeds, 95% t band")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("root", help="bin/ablate.py --workdir: one subfolder per variant")
  p.add_argument("--out", default=None, help="output folder (default: results/<env>)")
  p.add_argument("--variants", default=None, help="comma-separated subset (default: every variant folder)")
  p.add_argument("--seeds", default=None, help="expected seeds (default: each variant's seeds.json)")
  p.add_argument("--allow_missing", action="store_true", help="report the seeds present, naming those missing")
  p.add_argument("--reps", type=int, default=50_000, help="bootstrap resamples")
  a = p.parse_args(argv)
  root = Path(a.root)
  names = a.variants.split(",") if a.variants else sorted(d.name for d in root.iterdir()
                                                         if (d / "seeds.json").exists()) if root.exists() else []
  if not names:
    print(f"error: no variant folders (with seeds.json) in {root}", file=sys.stderr)
    return 2
  seeds = [int(s) for s in a.seeds.split(",")] if a.seeds else None
  variants = {n: load_variant(root / n, seeds) for n in names}
  missing = {n: v["missing"] for n, v in variants.items() if v["missing"]}
  if missing:
    msg = "; ".join(f"{n}: " + ", ".join(f"seed {s} {why}" for s, why in m.items()) for n, m in missing.items())
    if not a.allow_missing:
      print(f"error: missing seeds, so no averages: {msg}. Finish them (rerun bin/ablate.py) or pass "
            f"--allow_missing to report the seeds present.", file=sys.stderr)
      return 1
    print(f"warning: missing seeds, reported as such: {msg}", file=sys.stderr)
  env_names = {v["env_name"] for v in variants.values()}
  if len(env_names) != 1:
    print(f"error: the variants are of different environments {sorted(map(str, env_names))}", file=sys.stderr)
    return 2
  env_name = env_names.pop()
  out = Path(a.out) if a.out else Path("results") / str(env_name)
  out.mkdir(parents=True, exist_ok=True)
  rows = analyse(variants, reps=a.reps)
  write_markdown(out / "ablations.md", rows, variants, env_name, root, a.reps)
  write_csv(out / "ablations.csv", rows)
  plot_curves(out / "ablations.png", variants, env_name)
  print(f"wrote {out / 'ablations.md'}, {out / 'ablations.csv'}, {out / 'ablations.png'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
