"""The paper's Table 4 (ablations) and Table 5 (baselines), with the statistics of its section 5.2, from `lfa_jax.run.ablate` folders.

Each root is an ablation folder (bin/ablate.py --workdir) of one environment; its variant folders are LFA's
variants (joint, nodp, rnn_pred, fixedrep) and the frame-stack baselines (ppo_stack,
sac_stack). `ablations.md` (Table 4) has the LFA variants, `baselines.md` (Table 5) LFA
(joint) and the baselines; each is written when it has a row besides joint. Per row and
environment: the final evaluation return of each seed (its last `eval/return_mean`, which the
trainers write at train.total_steps), mean +- std (ddof=1) over seeds, the 95% t interval of
the mean, the IQM with a 95% stratified-bootstrap interval, and the training wall-clock (all
its seeds in one process). Against `joint`: paired t-tests by seed with Bonferroni correction
over the rows compared in that table, the 95% t interval of the mean difference and Cohen's d
(paired, d_z). See `lfa_jax.analysis.stats`.

A seed without a finished run (no metrics, or its last evaluation before train.total_steps)
is missing. The report then stops and names the missing seeds, unless `allow_missing`, in
which case it reports the seeds present, says which are missing, and pairs only the seeds
both rows have. `write_report` is bin/report.py.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lfa_jax.run import layout
from lfa_jax.analysis import stats

KEY = "eval/return_mean"
REFERENCE = "joint"
# name, paper table, label of the row column, rows in the paper's order, row names
TABLES = (
    ("ablations", "Ablations", "Table 4", "Variant", ("nodp", "rnn_pred", "fixedrep", "joint"),
     {"joint": "Joint (LFA)", "nodp": "NoDP", "rnn_pred": "RNN-Pred", "fixedrep": "FixedRep"}),
    ("baselines", "Baselines", "Table 5", "Method", ("joint", "ppo_stack", "sac_stack"),
     {"joint": "LFA (joint)", "ppo_stack": "PPO (4-frame stack)", "sac_stack": "SAC (4-frame stack)"}),
)
BASELINES = ("ppo_stack", "sac_stack")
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
    recs = [r for r in layout.read_metrics(workdir, s) if KEY in r]
    if not recs:
      missing[s] = "no evaluation"
      continue
    if recs[-1]["step"] < total:
      missing[s] = f"unfinished, last evaluation at step {recs[-1]['step']} of {total}"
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


def _ordered(names, order) -> list[str]:
  return sorted(names, key=lambda v: (order.index(v) if v in order else len(order), v))


def analyse(variants: dict, names=None, reps: int = 50_000) -> list[dict]:
  """One row per variant in `names` (default: all): description, IQM + CI, and the paired test against joint.

  Bonferroni corrects over the rows of `names` other than joint: the comparisons of one table.
  """
  names = list(variants) if names is None else [n for n in names if n in variants]
  ref = variants.get(REFERENCE)
  compared = [v for v in names if v != REFERENCE and ref is not None]
  rows = []
  for name in names:
    v = variants[name]
    seeds = sorted(v["finals"])
    x = np.array([v["finals"][s] for s in seeds])
    d = stats.describe(x)
    lo, hi = stats.stratified_bootstrap_ci(x, reps=reps)
    row = {"env": v["env_name"], "variant": name, "n": d.n, "n_expected": len(v["expected"]), "mean": d.mean,
           "std": d.std, "ci_low": d.ci_low, "ci_high": d.ci_high, "iqm": stats.iqm(x), "iqm_low": lo,
           "iqm_high": hi, "time_h": v["wall_s"] / 3600 if v["wall_s"] else float("nan"),
           "missing": ", ".join(f"{s} ({why})" for s, why in v["missing"].items()),
           "seeds": " ".join(str(s) for s in seeds)}
    if name != REFERENCE and ref is not None:
      common = [s for s in seeds if s in ref["finals"]]
      t = stats.paired_test([v["finals"][s] for s in common], [ref["finals"][s] for s in common])
      row.update({"pairs": t.n, "diff": t.mean_diff, "diff_low": t.ci_low, "diff_high": t.ci_high, "t": t.t,
                  "p": t.p, "p_bonferroni": stats.bonferroni(t.p, len(compared)), "cohens_d": t.d})
    rows.append(row)
  return rows


def write_markdown(path: Path, table, names, envs, rows, reps: int) -> None:
  """`envs`: env name -> (root, variants); `rows`: env name -> analyse() rows of `names`."""
  _, title, paper, label, _, display = table
  name_of = lambda v: display.get(v, v)  # noqa: E731
  env_list = list(envs)
  ref_name = name_of(REFERENCE)
  episodes = sorted({str(v["eval_episodes"]) for _, variants in envs.values() for v in variants.values()})
  roots = ", ".join(f"`{root}`" for root, _ in envs.values())
  lines = [f"# {title} on {', '.join(ENV_NAMES.get(e, e) for e in env_list)} (paper {paper})", "",
           f"Source: {roots} (bin/ablate.py). Final evaluation return per seed: its last `{KEY}`, "
           f"{'/'.join(episodes)}-episode deterministic evaluation at train.total_steps. Mean ± std (ddof=1) over seeds. "
           f"Time: wall-clock of the row's run, all its seeds in one process"
           f"{', summed over the environments' if len(env_list) > 1 else ''}.", ""]
  missing = [r for e in env_list for r in rows[e] if r["missing"]]
  if missing:
    lines += ["**Missing seeds — these rows are over the seeds present only:**", ""]
    lines += [f"- {name_of(r['variant'])}" + (f" ({ENV_NAMES.get(r['env'], r['env'])})" if len(env_list) > 1 else "")
              + f": {r['missing']}" for r in missing]
    lines += [""]
  lines += [f"| {label} | " + " | ".join(ENV_NAMES.get(e, e) for e in env_list) + " | Time (h) |",
            "|---|" + "---|" * len(env_list) + "---|"]
  for name in names:
    cells, hours = [], []
    for e in env_list:
      r = next((r for r in rows[e] if r["variant"] == name), None)
      if r is None:
        cells.append("—")
        continue
      n = f" (n={r['n']} of {r['n_expected']})" if r["n"] != r["n_expected"] else ""
      cells.append(f"{_fmt(r['mean'])} ± {_fmt(r['std'])}{n}")
      hours.append(r["time_h"])
    lines.append(f"| {name_of(name)} | " + " | ".join(cells) + f" | {_fmt(float(np.sum(hours)), 2)} |")
  m = len([n for n in names if n != REFERENCE])
  lines += ["", "## Statistics", "",
            f"95% t interval of the mean; IQM (25% trimmed mean) with a 95% percentile stratified-bootstrap "
            f"interval over seeds ({reps:,} resamples, numpy Generator(0)); against {ref_name}: paired "
            f"two-sided t-test by seed, p Bonferroni-corrected for the {m} comparison(s) per environment, 95% t "
            f"interval of the mean difference ({label.lower()} − joint), Cohen's d_z = mean(diff) / std(diff).", ""]
  for e in env_list:
    root, variants = envs[e]
    if len(env_list) > 1:
      lines += [f"### {ENV_NAMES.get(e, e)}", ""]
    lines += [f"| {label} | n | Mean [95% CI] | IQM [95% bootstrap CI] | Diff vs joint [95% CI] | t | p | "
              "p (Bonferroni) | Cohen's d |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows[e]:
      base = (f"| {name_of(r['variant'])} | {r['n']} | {_fmt(r['mean'])} [{_fmt(r['ci_low'])}, "
              f"{_fmt(r['ci_high'])}] | {_fmt(r['iqm'])} [{_fmt(r['iqm_low'])}, {_fmt(r['iqm_high'])}] |")
      if "p" in r:
        base += (f" {_fmt(r['diff'])} [{_fmt(r['diff_low'])}, {_fmt(r['diff_high'])}] | {_fmt(r['t'], 2)} | "
                 f"{_p(r['p'])} | {_p(r['p_bonferroni'])} | {_fmt(r['cohens_d'], 2)} |")
      elif r["variant"] == REFERENCE:
        base += " (reference) | | | | |"
      else:
        base += " n/a (no joint) | | | | |"
      lines.append(base)
    lines += ["", "Per-seed final returns:", ""]
    for r in rows[e]:
      v = variants[r["variant"]]
      lines.append(f"- {name_of(r['variant'])}: " +
                   ", ".join(f"seed {s}: {v['finals'][s]:.1f}" for s in sorted(v["finals"])))
    lines += ["", "Runs: " + "; ".join(
        f"{name_of(r['variant'])}: {variants[r['variant']]['total_steps']} steps per seed, seed_exec "
        f"{variants[r['variant']]['seed_exec']} on {variants[r['variant']]['backend']}" for r in rows[e]), ""]
    if REFERENCE not in variants:
      lines += [f"No `{REFERENCE}` row in `{root}`: no tests against it.", ""]
  lines += [f"Learning curves: `{path.with_suffix('.png').name}` (mean over seeds with a 95% t band)."]
  path.write_text("\n".join(lines) + "\n")


CSV_FIELDS = ("env", "variant", "n", "n_expected", "mean", "std", "ci_low", "ci_high", "iqm", "iqm_low", "iqm_high",
              "time_h", "pairs", "diff", "diff_low", "diff_high", "t", "p", "p_bonferroni", "cohens_d", "seeds",
              "missing")


def write_csv(path: Path, rows) -> None:
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, CSV_FIELDS)
    w.writeheader()
    for r in rows:
      w.writerow({k: r.get(k, "") for k in CSV_FIELDS})


def plot_curves(path: Path, table, names, envs) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  _, title, _, _, _, display = table
  fig, axes = plt.subplots(1, len(envs), figsize=(7 * len(envs), 4.2), squeeze=False)
  for ax, (env_name, (_, variants)) in zip(axes[0], envs.items()):
    for name in names:
      curves = variants[name]["curves"] if name in variants else {}
      if not curves:
        continue
      common = sorted(set.intersection(*[set(s.tolist()) for s, _ in curves.values()]))
      grid = np.array([[vals[list(steps).index(c)] for c in common] for steps, vals in curves.values()])
      mean, half = stats.mean_band(grid)
      line, = ax.plot(common, mean, lw=2, label=f"{display.get(name, name)} (n={len(curves)})")
      ax.fill_between(common, mean - half, mean + half, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("environment steps (per seed)")
    ax.set_ylabel(f"{KEY} (deterministic)")
    ax.set_title(f"{title}, {ENV_NAMES.get(env_name, env_name)}: mean over seeds, 95% t band")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def table_names(table, present) -> list[str]:
  """The rows of `table` among the variant names `present`; unknown names go to the ablations table."""
  key, _, _, _, order, _ = table
  known = {n for t in TABLES for n in t[4]}
  mine = [n for n in present if n in order or (key == "ablations" and n not in known)]
  return _ordered(mine, order) if any(n != REFERENCE for n in mine) else []


def write_report(roots: Sequence, out=None, variants: Optional[Sequence[str]] = None,
                 seeds: Optional[Sequence[int]] = None, allow_missing: bool = False, reps: int = 50_000) -> int:
  """Tables 4 and 5 of the ablation folders `roots` (one per environment) as .md, .csv and .png under `out`.

  `out` defaults to results/<env> (one root only); `variants` to every variant folder (with
  seeds.json) of each root, `seeds` to each variant's seeds.json. A mistake in the arguments
  raises ValueError. Missing seeds without `allow_missing`: names them on stderr and returns 1
  (writing nothing); otherwise returns 0.
  """
  if not roots:
    raise ValueError("give at least one ablation folder (bin/ablate.py --workdir)")
  envs = {}
  for root in map(Path, roots):
    names = list(variants) if variants else sorted(d.name for d in root.iterdir()
                                                   if (d / "seeds.json").exists()) if root.exists() else []
    if not names:
      raise ValueError(f"no variant folders (with seeds.json) in {root}")
    loaded = {n: load_variant(root / n, seeds) for n in names}
    env_names = {v["env_name"] for v in loaded.values()}
    if len(env_names) != 1:
      raise ValueError(f"the variants in {root} are of different environments {sorted(map(str, env_names))}; "
                       f"give one root per environment")
    env_name = env_names.pop()
    if env_name in envs:
      raise ValueError(f"{envs[env_name][0]} and {root} are both {env_name}; give one root per environment")
    envs[env_name] = (root, loaded)
  missing = {f"{n} ({e})" if len(envs) > 1 else n: v["missing"] for e, (_, vs) in envs.items()
             for n, v in vs.items() if v["missing"]}
  if missing:
    msg = "; ".join(f"{n}: " + ", ".join(f"seed {s} {why}" for s, why in m.items()) for n, m in missing.items())
    if not allow_missing:
      print(f"error: missing seeds, so no averages: {msg}. Finish them (rerun bin/ablate.py) or pass "
            f"--allow_missing to report the seeds present.", file=sys.stderr)
      return 1
    print(f"warning: missing seeds, reported as such: {msg}", file=sys.stderr)
  if out is None and len(envs) > 1:
    raise ValueError("several environments need --out (one folder for the joint tables)")
  out = Path(out) if out else Path("results") / str(next(iter(envs)))
  out.mkdir(parents=True, exist_ok=True)
  present = list(dict.fromkeys(n for _, vs in envs.values() for n in vs))
  written = []
  for table in TABLES:
    names = table_names(table, present)
    if not names:
      continue
    rows = {e: analyse(vs, names, reps=reps) for e, (_, vs) in envs.items()}
    stem = out / table[0]
    write_markdown(stem.with_suffix(".md"), table, names, envs, rows, reps)
    write_csv(stem.with_suffix(".csv"), [r for e in envs for r in rows[e]])
    plot_curves(stem.with_suffix(".png"), table, names, envs)
    written += [stem.with_suffix(x) for x in (".md", ".csv", ".png")]
  if not written:
    raise ValueError(f"nothing to compare: only {present}; a table needs a row besides {REFERENCE}")
  print("wrote " + ", ".join(map(str, written)))
  return 0
