"""The paper's Table 4 (ablations) and Table 5 (baselines), with the statistics of its section 5.2, from `lfa_jax.run.ablate` folders.

Each root is an ablation folder (bin/ablate.py --workdir) of one environment; its variant folders are LFA's
variants (joint, nodp, rnn_pred, fixedrep) and the frame-stack baselines (ppo_stack,
sac_stack). `ablations.md` (Table 4) has the LFA variants, `baselines.md` (Table 5) LFA
(joint) and the baselines; each is written when it has a row besides joint. Per row and
environment: the final evaluation return of each seed (by default its last `eval/return_mean`,
which the trainers write at train.total_steps), mean +- std (ddof=1) over seeds, the 95% t interval of
the mean, the IQM with a 95% stratified-bootstrap interval, and the training wall-clock (all
its seeds in one process). Against `joint`: paired t-tests by seed with Bonferroni correction
over the rows compared in that table, the 95% t interval of the mean difference and Cohen's d
(paired, d_z). See `lfa_jax.analysis.stats`.

Returns from final evaluations instead (`returns='final_eval:<policy>_<episodes>_<set>'`, bin/report.py
--returns): each seed's return is the mean of its evaluation in `<variant>/final_eval/<name>.json`,
which `bin/evaluate.py --workdir <variant> --all_seeds --policy <policy> --episodes <episodes> --seed_set <set>`
writes (`lfa_jax.run.evaluate.evaluate_all_seeds`: the final params, the latest checkpoint, on the
'dev' or 'report' episode seeds, never those the checkpoints were chosen on; an earlier name without
a set holds 'dev' episodes, docs/protocol.md); the markdown says which
source the returns come from. A missing file, or a seed it lacks, is an error naming that
command. Extra rows (`extra_rows`, bin/report.py --extra_rows) are other policies of a variant,
`<variant>:<policy>_<episodes>_<set>[=<label>]` (e.g. joint:random_100_dev=Uniform random), read from the
same files and compared against joint like a variant (paired by training seed; they count in
the Bonferroni correction of their table: the baselines table for joint and the baselines, the
ablations table for the other LFA variants); they need `returns` from final evaluations too.

A seed without a finished run (no metrics, or its last evaluation before train.total_steps;
with final evaluations, params before train.total_steps) is missing. The report then stops and
names the missing seeds, unless `allow_missing`, in which case it reports the seeds present,
says which are missing, and pairs only the seeds both rows have. `write_report` is bin/report.py.

A root may instead be one run folder (it has seeds.json: a bin/train.py workdir, or bin/merge.py's
join of one config's seeds trained apart, as scripts/headline.sh makes): it is one variant, named
by its run (`run_variant_name`: joint for LFA), and its extra rows name that variant. Such roots
(all of them, one per environment) get one table, `report.md` / `.csv` / `.png`, written with the
run's row alone too, and the markdown lists each seed's wall clock, machine and compute dtype
(`seed_runs`).
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lfa_jax.errors import MissingPathError, UsageError
from lfa_jax.run import layout
from lfa_jax.analysis import stats

KEY = "eval/return_mean"
REFERENCE = "joint"
# Where a seed's return comes from: its last KEY (the default), or final_eval:<name> (module docstring).
LAST_EVAL = "last_eval"
FINAL_EVAL = "final_eval"
# name, paper table, label of the row column, rows in the paper's order, row names
TABLES = (
    ("ablations", "Ablations", "Table 4", "Variant", ("nodp", "rnn_pred", "fixedrep", "joint"),
     {"joint": "Joint (LFA)", "nodp": "NoDP", "rnn_pred": "RNN-Pred", "fixedrep": "FixedRep"}),
    ("baselines", "Baselines", "Table 5", "Method", ("joint", "ppo_stack", "sac_stack"),
     {"joint": "LFA (joint)", "ppo_stack": "PPO (4-frame stack)", "sac_stack": "SAC (4-frame stack)"}),
)
# The table of run folders read as one variant each (a merged multi-seed run): its policies over training seeds.
SEEDS_TABLE = ("report", "Final returns over training seeds", None, "Row", (REFERENCE,),
               {"joint": "LFA (joint)", "ppo_stack": "PPO (4-frame stack)", "sac_stack": "SAC (4-frame stack)"})
BASELINES = ("ppo_stack", "sac_stack")
ENV_NAMES = {"takecover": "Take Cover", "carracing": "CarRacing", "defendline": "Defend Line", "toy": "Toy"}


def _evaluate():
  """lfa_jax.run.evaluate, which names the final-evaluation files (imported only when they are read)."""
  from lfa_jax.run import evaluate
  return evaluate


def parse_returns(returns: Optional[str]) -> Optional[str]:
  """None for 'last_eval' (the default), the final evaluation's name for 'final_eval:<policy>_<episodes>'."""
  text = (returns or LAST_EVAL).strip()
  if text == LAST_EVAL:
    return None
  kind, _, name = text.partition(":")
  if kind != FINAL_EVAL or not name:
    raise UsageError(f"--returns must be {LAST_EVAL!r} (each seed's last {KEY}) or {FINAL_EVAL}:<policy>_<episodes> "
                     f"(its final evaluation by bin/evaluate.py --all_seeds, e.g. {FINAL_EVAL}:greedy_100_dev), "
                     f"got {text!r}")
  _evaluate().parse_final_eval_name(name)
  return name


def load_final_eval(wd, name: str, seeds: Sequence[int], total: int) -> tuple[dict, dict, dict]:
  """(returns {seed: mean}, missing {seed: why}, source) of the seeds of `<workdir>/final_eval/<name>.json`.

  `wd`: a `layout.Workdir` (or its path). A missing file or seed raises FileNotFoundError / ValueError naming
  the bin/evaluate.py command that writes it; a seed whose final params are before `total` env steps is missing
  (unfinished).
  """
  ev = _evaluate()
  wd = layout.Workdir.of(wd)
  policy, episodes, seed_set = ev.parse_final_eval_name(name)
  path = wd.final_eval_dir / f"{name}.json"
  command = ev.final_eval_command(wd.path, policy, episodes, seed_set)
  if name != ev.final_eval_name(policy, episodes, seed_set):  # a name from before the dev set: write that file
    command += f" --out {path}"
  if not path.exists():
    raise MissingPathError(f"no final evaluation {path}: write it with `{command}`")
  try:
    doc = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise UsageError(f"{path} is corrupt ({e}); write it again with `{command}`") from None
  got = (doc.get("policy"), doc.get("episodes"), ev.evaluation.recorded_seed_set(doc))
  if got != (policy, episodes, seed_set):
    raise UsageError(f"{path} holds a {got[0]} evaluation of {got[1]} episodes on the {got[2]} seeds, not what its "
                     f"name says; write it again with `{command}`")
  results = doc.get("results", {})
  absent = [s for s in seeds if str(s) not in results]
  if absent:
    raise UsageError(f"{path} has no seed(s) {absent} (it holds {sorted(int(s) for s in results)}); "
                     f"complete it with `{command}`")
  finals, missing = {}, {}
  for s in seeds:
    r = results[str(s)]
    if len(r["returns"]) != episodes:
      raise UsageError(f"{path}: seed {s} has {len(r['returns'])} returns, not {episodes}; write it again with "
                       f"`{command}`")
    if r.get("env_steps") is not None and r["env_steps"] < total:
      missing[s] = f"unfinished, final params at env step {r['env_steps']} of {total} ({path.name})"
      continue
    finals[s] = float(np.mean(r["returns"]))
  return finals, missing, {"name": name, "policy": policy, "episodes": episodes, "seed_set": seed_set,
                           "path": str(path)}


def load_variant(workdir, seeds=None, returns: str = LAST_EVAL) -> dict:
  """Final returns and curves of one variant's seeds; lists the missing ones and why.

  `workdir`: the variant's run folder (a `layout.Workdir`, or its path). `returns`: 'last_eval'
  (each seed's last KEY) or 'final_eval:<name>' (module docstring); the curves are the
  in-training KEY either way.
  """
  name = parse_returns(returns)
  wd = layout.Workdir.of(workdir)
  config = wd.config
  summary = wd.summary() or {}
  expected = [int(s) for s in (seeds if seeds is not None else wd.seeds)]
  total = int(summary.get("total_steps") or config.train.total_steps)
  finals, curves, missing = {}, {}, {}
  for s in expected:
    recs = [r for r in wd.read_metrics(s) if KEY in r]
    if name is not None:  # the returns are the final evaluation's; the curves, where there are some, the log's
      if recs:
        curves[s] = (np.array([r["step"] for r in recs]), np.array([float(r[KEY]) for r in recs]))
      continue
    if not recs:
      missing[s] = "no evaluation"
      continue
    if recs[-1]["step"] < total:
      missing[s] = f"unfinished, last evaluation at step {recs[-1]['step']} of {total}"
      continue
    finals[s] = float(recs[-1][KEY])
    curves[s] = (np.array([r["step"] for r in recs]), np.array([float(r[KEY]) for r in recs]))
  source = None
  if name is not None:
    finals, missing, source = load_final_eval(wd, name, expected, total)
    curves = {s: c for s, c in curves.items() if s in finals}
  return {"name": wd.path.name, "env_name": config.env_name, "expected": expected, "finals": finals,
          "curves": curves, "missing": missing, "wall_s": summary.get("wall_s"), "total_steps": total,
          "seed_exec": summary.get("seed_exec"), "backend": summary.get("backend"),
          "eval_episodes": config.eval.episodes,
          "returns": LAST_EVAL if name is None else f"{FINAL_EVAL}:{name}", "final_eval": source,
          "runs": seed_runs(wd, expected, summary)}


def seed_runs(wd: layout.Workdir, seeds, summary: dict) -> list[dict]:
  """Per seed: the wall clock of the run that trained it, the machines it ran on, and its compute dtype.

  A merged run (bin/merge.py) lists its pieces under summary['merged_from']; a seed's wall clock is
  its piece's, which `shared_with` names when that piece trained other seeds in the same process.
  The machines are those its piece started on (summary 'starts'), else its seed_<s>/config.json's log.machine.
  """
  pieces = summary.get("merged_from") or [{"seeds": summary.get("seeds", seeds), "wall_s": summary.get("wall_s"),
                                           "starts": summary.get("starts", [])}]
  out = []
  for s in seeds:
    piece = next((p for p in pieces if s in [int(x) for x in p.get("seeds", [])]), {})
    seed_config = wd.saved_seed_config(s)
    machines = list(dict.fromkeys(start["machine"] for start in piece.get("starts", []) if start.get("machine")))
    if not machines and seed_config.log.machine:
      machines = [seed_config.log.machine]
    out.append({"seed": int(s), "wall_s": piece.get("wall_s"),
                "shared_with": [int(x) for x in piece.get("seeds", []) if int(x) != s],
                "machines": machines, "compute_dtype": seed_config.net.compute_dtype})
  return out


def run_variant_name(workdir) -> str:
  """The row name of a run folder read as one variant: LFA's variant (joint, nodp, ...), or a baseline's algo."""
  wd = layout.Workdir.of(workdir)
  return wd.config.variant if wd.algo == "lfa" else wd.algo


_EXTRA_ROW = re.compile(r"(?P<variant>[^:=]+):(?P<name>[^:=]+)(?:=(?P<label>.+))?")


def parse_extra_rows(specs: Optional[Sequence[str]]) -> list[tuple[str, str, str]]:
  """(row id '<variant>:<name>', variant, label or '') of each `<variant>:<policy>_<episodes>[=<label>]`."""
  rows = []
  for spec in specs or ():
    m = _EXTRA_ROW.fullmatch(spec.strip())
    if not m:
      raise UsageError(f"--extra_rows entry {spec!r}: expected <variant>:<policy>_<episodes>[=<label>], e.g. "
                       f"joint:sample_100_dev=LFA (sampled policy)")
    variant, name = m["variant"].strip(), m["name"].strip()
    _evaluate().parse_final_eval_name(name)
    row = f"{variant}:{name}"
    if row in [r for r, _, _ in rows]:
      raise UsageError(f"--extra_rows names {row} twice")
    rows.append((row, variant, (m["label"] or "").strip()))
  return rows


def load_extra_row(root: Path, row: str, variant: str, seeds=None, folder=None) -> dict:
  """An extra row: the final evaluation `row` ('<variant>:<name>') of the variant's seeds, without curves.

  `folder`: the variant's run folder, a `layout.Workdir` or its path (default `root/variant`; `root` itself when
  it is one run).
  """
  folder = root / variant if folder is None else folder
  if not Path(folder).is_dir():
    raise UsageError(f"--extra_rows {row}: no variant folder {folder}")
  v = load_variant(folder, seeds, f"{FINAL_EVAL}:{row.split(':', 1)[1]}")
  return dict(v, name=row, curves={}, wall_s=None, extra=variant)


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
    if v.get("returns", LAST_EVAL) != LAST_EVAL:
      row["returns"] = v["returns"]
    if name != REFERENCE and ref is not None:
      common = [s for s in seeds if s in ref["finals"]]
      t = stats.paired_test([v["finals"][s] for s in common], [ref["finals"][s] for s in common])
      row.update({"pairs": t.n, "diff": t.mean_diff, "diff_low": t.ci_low, "diff_high": t.ci_high, "t": t.t,
                  "p": t.p, "p_bonferroni": stats.bonferroni(t.p, len(compared)), "cohens_d": t.d})
    rows.append(row)
  return rows


_POLICY_TEXT = {"greedy": "greedy (deterministic) evaluation of its final params (the latest checkpoint)",
                "sample": "evaluation sampling the policy of its final params (the latest checkpoint)",
                "random": "evaluation of a uniformly random policy"}


def _final_eval_text(source: dict) -> str:
  """'100-episode greedy (deterministic) evaluation of ... on its 'dev' seeds, ...' for a final evaluation."""
  note = {"dev": ", the tuning episodes, disjoint from the checkpoint-selection seeds",
          "report": ", fresh episodes that nothing was chosen on, disjoint from the checkpoint-selection seeds",
          "select": ", the checkpoint-selection seeds"}[source["seed_set"]]
  return f"{source['episodes']}-episode {_POLICY_TEXT[source['policy']]} on its '{source['seed_set']}' seeds{note}"


def _returns_text(envs, names) -> str:
  """The sentence saying where the per-seed returns of the rows `names` come from."""
  variants = [v for _, vs in envs.values() for n, v in vs.items() if n in names and not v.get("extra")]
  sources = {v["returns"]: v["final_eval"] for v in variants}
  if set(sources) == {LAST_EVAL}:
    episodes = sorted({str(v["eval_episodes"]) for _, vs in envs.values() for v in vs.values()})
    return (f"Final evaluation return per seed: its last `{KEY}`, "
            f"{'/'.join(episodes)}-episode deterministic evaluation at train.total_steps.")
  texts = [f"the mean return of its {_final_eval_text(src)} (`<variant>/final_eval/{src['name']}.json`, "
           f"bin/evaluate.py --all_seeds)" if src else f"its last `{KEY}`" for src in sources.values()]
  return f"Final evaluation return per seed: {'; '.join(texts)}, not the in-training `{KEY}`."


def write_markdown(path: Path, table, names, envs, rows, reps: int, labels: Optional[dict] = None) -> None:
  """`envs`: env name -> (root, variants); `rows`: env name -> analyse() rows of `names`; `labels`: extra rows'."""
  key, title, paper, label, _, display = table
  display = {**display, **(labels or {})}
  name_of = lambda v: display.get(v, v)  # noqa: E731
  env_list = list(envs)
  ref_name = name_of(REFERENCE)
  roots = ", ".join(f"`{root}`" for root, _ in envs.values())
  one_run = key == SEEDS_TABLE[0]  # each root is one run folder, read as one variant
  lines = [f"# {title} on {', '.join(ENV_NAMES.get(e, e) for e in env_list)}"
           + (f" (paper {paper})" if paper else ""), "",
           f"Source: {roots} " + ("(one run folder each: bin/train.py, or bin/merge.py of its seeds' runs). "
                                  if one_run else "(bin/ablate.py). ")
           + f"{_returns_text(envs, names)} Mean ± std (ddof=1) over seeds. "
           + ("Time: wall-clock of the run, summed over the runs its seeds were merged from (per seed below)"
              if one_run else "Time: wall-clock of the row's run, all its seeds in one process")
           + f"{', summed over the environments' if len(env_list) > 1 else ''}.", ""]
  extra = {n: v for _, vs in envs.values() for n, v in vs.items() if n in names and v.get("extra")}
  if extra:
    lines += ["Extra rows, other policies of a variant, compared against joint like the others (paired by training "
              "seed, counted in the Bonferroni correction): " + "; ".join(
                  f"{name_of(n)}: {v['extra']}'s {_final_eval_text(v['final_eval'])} "
                  f"(`{'' if one_run else v['extra'] + '/'}final_eval/{v['final_eval']['name']}.json`)"
                  for n, v in extra.items()) + ".", ""]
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
    if one_run:
      lines += ["", "Per seed, the run that trained it (a wall clock shared with other seeds trained in the same "
                "process says so):", "", "| seed | wall clock (h) | machine | compute dtype |", "|---|---:|---|---|"]
      for n, v in variants.items():
        if v.get("extra"):
          continue
        for run in v["runs"]:
          shared = f" (with seeds {', '.join(map(str, run['shared_with']))})" if run["shared_with"] else ""
          hours = _fmt(run["wall_s"] / 3600, 2) if run["wall_s"] else "n/a"
          lines.append(f"| {run['seed']} | {hours}{shared} | {'; '.join(run['machines']) or 'n/a'} | "
                       f"{run['compute_dtype'] or 'n/a'} |")
    lines += ["", "Runs: " + "; ".join(
        f"{name_of(r['variant'])}: {variants[r['variant']]['total_steps']} steps per seed, seed_exec "
        f"{variants[r['variant']]['seed_exec']} on {variants[r['variant']]['backend']}" for r in rows[e]
        if not variants[r["variant"]].get("extra")), ""]
    if REFERENCE not in variants:
      lines += [f"No `{REFERENCE}` row in `{root}`: no tests against it.", ""]
  in_training = any(v.get("returns", LAST_EVAL) != LAST_EVAL for _, vs in envs.values() for v in vs.values())
  lines += [f"Learning curves: `{path.with_suffix('.png').name}` ("
            + (f"the in-training `{KEY}`, " if in_training else "") + "mean over seeds with a 95% t band)."]
  path.write_text("\n".join(lines) + "\n")


CSV_FIELDS = ("env", "variant", "n", "n_expected", "mean", "std", "ci_low", "ci_high", "iqm", "iqm_low", "iqm_high",
              "time_h", "pairs", "diff", "diff_low", "diff_high", "t", "p", "p_bonferroni", "cohens_d", "seeds",
              "missing")


def write_csv(path: Path, rows) -> None:
  """One line per row; a `returns` column (the source of each row's returns) when one is not the last eval."""
  fields = CSV_FIELDS + (("returns",) if any("returns" in r for r in rows) else ())
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fields)
    w.writeheader()
    for r in rows:
      w.writerow({k: r.get(k, "") for k in fields})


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


def extra_table(variant: str) -> str:
  """The table of an extra row of `variant`: the baselines table for joint and the baselines, else the ablations."""
  return "baselines" if variant == REFERENCE or variant in BASELINES else "ablations"


def table_names(table, present, extra: Optional[dict] = None, alone: bool = False) -> list[str]:
  """The rows of `table` among the variant names `present`; unknown names go to the ablations table.

  `extra`: extra row id -> its variant; they follow the variants of their table (`extra_table`), in order.
  `alone`: the runs' table (SEEDS_TABLE), every row in it, written with a single row too.
  """
  key, _, _, _, order, _ = table
  if alone:
    return _ordered(present, order) + list(extra or {})
  known = {n for t in TABLES for n in t[4]}
  mine = _ordered([n for n in present if n in order or (key == "ablations" and n not in known)], order)
  mine += [row for row, variant in (extra or {}).items() if extra_table(variant) == key]
  return mine if any(n != REFERENCE for n in mine) else []


def write_report(roots: Sequence, out=None, variants: Optional[Sequence[str]] = None,
                 seeds: Optional[Sequence[int]] = None, allow_missing: bool = False, reps: int = 50_000,
                 returns: str = LAST_EVAL, extra_rows: Optional[Sequence[str]] = None) -> int:
  """Tables 4 and 5 of the ablation folders `roots` (one per environment) as .md, .csv and .png under `out`.

  `out` defaults to results/<env> (one root only); `variants` to every variant folder (with
  seeds.json) of each root, `seeds` to each variant's seeds.json. `returns`: where each seed's
  return comes from, 'last_eval' or 'final_eval:<policy>_<episodes>'; `extra_rows`: other
  policies of a variant as rows, '<variant>:<policy>_<episodes>[=<label>]' (module docstring;
  they need final_eval returns). A mistake in the arguments, or a final evaluation not written
  yet, raises ValueError or FileNotFoundError. Missing seeds without `allow_missing`: names them
  on stderr and returns 1 (writing nothing); otherwise returns 0.
  """
  if not roots:
    raise UsageError("give at least one ablation folder (bin/ablate.py --workdir)")
  name = parse_returns(returns)
  extra = parse_extra_rows(extra_rows)
  if extra and name is None:
    raise UsageError(f"--extra_rows are final evaluations; compare them with final evaluations of the variants: "
                     f"pass --returns {FINAL_EVAL}:<policy>_<episodes> (e.g. {FINAL_EVAL}:greedy_100_dev), not a "
                     f"{KEY} of the in-training evaluation")
  labels = {row: label for row, _, label in extra if label}
  envs = {}
  single = [layout.is_run(root) for root in map(Path, roots)]
  if any(single) and not all(single):
    raise UsageError(f"give either ablation folders or run folders (with seeds.json), not both: "
                     f"{', '.join(str(r) for r, s in zip(roots, single) if s)} are runs, the others not")
  for root in map(Path, roots):
    if layout.is_run(root):  # one run folder (a merged multi-seed run, say): one variant, named by the run
      wd = layout.Workdir.open(root)
      folders = {run_variant_name(wd): wd}
      if variants and set(variants) != set(folders):
        raise UsageError(f"{root} is one run, variant {next(iter(folders))}; --variants {','.join(variants)} "
                         f"picks among an ablation folder's variants")
    else:
      names = list(variants) if variants else sorted(d.name for d in root.iterdir()
                                                     if (d / "seeds.json").exists()) if root.exists() else []
      if not names:
        raise UsageError(f"no variant folders (with seeds.json) in {root}")
      folders = {n: layout.Workdir.open(root / n) for n in names}
    loaded = {n: load_variant(folder, seeds, returns) for n, folder in folders.items()}
    loaded.update({row: load_extra_row(root, row, variant, seeds, folders.get(variant))
                   for row, variant, _ in extra})
    env_names = {v["env_name"] for v in loaded.values()}
    if len(env_names) != 1:
      raise UsageError(f"the variants in {root} are of different environments {sorted(map(str, env_names))}; "
                       f"give one root per environment")
    env_name = env_names.pop()
    if env_name in envs:
      raise UsageError(f"{envs[env_name][0]} and {root} are both {env_name}; give one root per environment")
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
    raise UsageError("several environments need --out (one folder for the joint tables)")
  out = Path(out) if out else Path("results") / str(next(iter(envs)))
  out.mkdir(parents=True, exist_ok=True)
  extra_of = {row: variant for row, variant, _ in extra}
  present = list(dict.fromkeys(n for _, vs in envs.values() for n in vs if n not in extra_of))
  written = []
  one_run = all(single)
  for table in (SEEDS_TABLE,) if one_run else TABLES:
    names = table_names(table, present, extra_of, alone=one_run)
    if not names:
      continue
    rows = {e: analyse(vs, names, reps=reps) for e, (_, vs) in envs.items()}
    stem = out / table[0]
    write_markdown(stem.with_suffix(".md"), table, names, envs, rows, reps, labels)
    write_csv(stem.with_suffix(".csv"), [r for e in envs for r in rows[e]])
    plot_curves(stem.with_suffix(".png"), table, names, envs)
    written += [stem.with_suffix(x) for x in (".md", ".csv", ".png")]
  if not written:
    raise UsageError(f"nothing to compare: only {present}; a table needs a row besides {REFERENCE}")
  print("wrote " + ", ".join(map(str, written)))
  return 0
