"""lfa_jax.analysis.stats against independent computations, and lfa_jax.analysis.report (bin/report.py) on a
hand-made ablation folder."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import special

from lfa_jax import cli
from lfa_jax import config as config_lib
from lfa_jax.analysis import report, stats

A = np.array([950.0, 930.0, 975.0, 940.0, 960.0])
B = np.array([780.0, 800.0, 760.0, 790.0, 770.0])
T_975_DF4 = 2.7764451051977987  # Student t quantile 0.975 at 4 degrees of freedom (tables)


def _report(*roots, **kwargs) -> int:
  """bin/report.py's exit status for `roots` and its flags as keywords (errors: one line on stderr, 2)."""
  return cli.call(report.write_report, [str(r) for r in roots], **kwargs)


def test_describe_is_mean_sample_std_and_t_interval():
  d = stats.describe(A)
  mean = sum(A) / 5
  sd = math.sqrt(sum((x - mean) ** 2 for x in A) / 4)
  assert d.n == 5 and d.mean == pytest.approx(mean) and d.std == pytest.approx(sd)
  half = T_975_DF4 * sd / math.sqrt(5)
  assert (d.ci_low, d.ci_high) == pytest.approx((mean - half, mean + half))
  one = stats.describe([3.0])
  assert one.mean == 3.0 and math.isnan(one.std) and math.isnan(one.ci_low)


def test_paired_t_test_matches_the_hand_formula():
  t = stats.paired_test(B, A)
  d = B - A
  n = d.size
  mean = d.sum() / n
  sd = math.sqrt(((d - mean) ** 2).sum() / (n - 1))
  t_hand = mean / (sd / math.sqrt(n))
  # Two-sided p of Student's t: the regularised incomplete beta I_{df/(df+t^2)}(df/2, 1/2).
  df = n - 1
  p_hand = special.betainc(df / 2, 0.5, df / (df + t_hand ** 2))
  assert t.t == pytest.approx(t_hand) and t.p == pytest.approx(p_hand) and t.df == 4
  assert t.mean_diff == pytest.approx(mean)
  half = T_975_DF4 * sd / math.sqrt(n)
  assert (t.ci_low, t.ci_high) == pytest.approx((mean - half, mean + half))
  assert t.d == pytest.approx(mean / sd)  # Cohen's d_z
  assert t.d < 0 and t.p < 0.001


def test_cohens_d_bonferroni_and_degenerate_cases():
  assert stats.cohens_d_paired([1.0, 2.0, 3.0], [0.0, 0.0, 0.0]) == pytest.approx(2.0 / 1.0)
  assert math.isnan(stats.cohens_d_paired([1.0, 2.0], [0.0, 1.0]))  # no spread in the differences
  assert stats.bonferroni(0.01, 3) == pytest.approx(0.03)
  assert stats.bonferroni(0.4, 3) == 1.0
  assert math.isnan(stats.bonferroni(float("nan"), 3))
  with pytest.raises(ValueError, match="same length"):
    stats.paired_test([1.0, 2.0], [1.0])


@pytest.mark.parametrize("n", [4, 5, 8, 12])
def test_iqm_is_the_mean_of_the_middle_half(n):
  x = np.random.default_rng(n).normal(size=n) * 100
  cut = int(0.25 * n)  # scipy trims int(proportion * n) from each end, as rliable does
  assert stats.iqm(x) == pytest.approx(np.sort(x)[cut:n - cut].mean())
  grid = x.reshape(-1, 2) if n % 2 == 0 else x[:, None]
  assert stats.iqm(grid) == pytest.approx(stats.iqm(x))  # over all runs and tasks


def test_stratified_bootstrap_matches_a_plain_loop_and_is_reproducible():
  scores = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [7.0, 35.0], [4.0, 90.0]])
  reps = 400
  got = stats.stratified_bootstrap_ci(scores, reps=reps, seed=3)
  assert got == stats.stratified_bootstrap_ci(scores, reps=reps, seed=3)
  # The same resampling written as a loop: runs drawn with replacement within each task (column).
  rng = np.random.default_rng(3)
  idx = rng.integers(0, 5, size=(reps, 5, 2))
  estimates = []
  for r in range(reps):
    sample = np.stack([scores[idx[r, :, k], k] for k in range(2)], axis=1)
    s = np.sort(sample.ravel())
    estimates.append(s[2:8].mean())  # IQM of 10 values: trim 2 from each end
  assert got == pytest.approx(tuple(np.percentile(estimates, [2.5, 97.5])))
  assert got[0] <= stats.iqm(scores) <= got[1]
  assert stats.stratified_bootstrap_ci(np.full(5, 7.0), reps=100) == (7.0, 7.0)
  assert all(math.isnan(v) for v in stats.stratified_bootstrap_ci([1.0], reps=10))


def test_mean_band():
  grid = np.array([[0.0, 2.0], [2.0, 4.0]])
  mean, half = stats.mean_band(grid)
  np.testing.assert_allclose(mean, [1.0, 3.0])
  np.testing.assert_allclose(half, 12.706204736174707 * math.sqrt(2.0) / math.sqrt(2))  # t_0.975(1) * sd / sqrt(n)


def _saved(env="takecover", variant="joint", total=2000, seed=0, **groups) -> dict:
  """A saved config.json of today's keys: `variant` (an LFA variant or a baseline's algo), `groups` {group: {field: value}}."""
  c = config_lib.default_config()
  algo = variant if variant in config_lib.BASELINES else "lfa"
  c.env_name, c.seed, c.algo, c.variant = env, seed, algo, variant if algo == "lfa" else "joint"
  c.train.total_steps, c.train.pretrain_steps, c.eval.episodes = total, 0, 10
  for group, fields in groups.items():
    c[group].update(fields)
  return json.loads(json.dumps(config_lib.validate(c).to_dict(), default=list))


def _fake_ablation(root: Path, finals: dict, total=2000, missing=(), env="takecover"):
  """An ablate.py folder: per variant seeds.json, summary.json, config.json, seed_<s>/metrics.jsonl."""
  for variant, values in finals.items():
    wd = root / variant
    seeds = list(values)
    wd.mkdir(parents=True)
    (wd / "seeds.json").write_text(json.dumps({"seeds": seeds}))
    (wd / "config.json").write_text(json.dumps(_saved(env, variant, total)))
    (wd / "summary.json").write_text(json.dumps({"wall_s": 7200.0, "total_steps": total, "seeds": seeds,
                                                 "seed_exec": "loop", "backend": "cpu"}))
    for s, v in values.items():
      if (variant, s) in missing:
        continue
      (wd / f"seed_{s}").mkdir()
      recs = [{"step": 1000, "eval/return_mean": v / 2}, {"step": 1500, "train/episode_return": 1.0},
              {"step": total, "eval/return_mean": v}]
      (wd / f"seed_{s}" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


SEEDS = (0, 42, 123, 456, 789)


def test_report_writes_table4_layout_and_statistics(tmp_path):
  finals = {"joint": dict(zip(SEEDS, A)), "nodp": dict(zip(SEEDS, B)),
            "fixedrep": dict(zip(SEEDS, A - np.array([100.0, 120.0, 90.0, 130.0, 110.0])))}
  _fake_ablation(tmp_path / "ablate", finals)
  out = tmp_path / "out"
  assert _report(tmp_path / "ablate", out=out, reps=2000) == 0
  md = (out / "ablations.md").read_text()
  assert "| Variant | Take Cover | Time (h) |" in md
  assert f"| NoDP | {B.mean():.1f} ± {B.std(ddof=1):.1f} | 2.00 |" in md
  assert "Missing" not in md
  rows = {r["variant"]: r for r in csv.DictReader(open(out / "ablations.csv"))}
  assert list(rows) == ["nodp", "fixedrep", "joint"]  # the paper's row order
  t = stats.paired_test(B, A)
  assert float(rows["nodp"]["t"]) == pytest.approx(t.t)
  assert float(rows["nodp"]["p_bonferroni"]) == pytest.approx(min(1.0, 2 * t.p))
  assert float(rows["nodp"]["cohens_d"]) == pytest.approx(t.d)
  assert float(rows["joint"]["iqm"]) == pytest.approx(np.sort(A)[1:4].mean())
  assert rows["joint"]["p"] == ""
  assert (out / "ablations.png").stat().st_size > 0


def test_report_names_missing_seeds_instead_of_averaging(tmp_path, capsys):
  finals = {"joint": dict(zip(SEEDS, A)), "nodp": dict(zip(SEEDS, B))}
  _fake_ablation(tmp_path / "ablate", finals, missing={("nodp", 456)})
  # An unfinished seed: its last evaluation is before total_steps.
  path = tmp_path / "ablate" / "joint" / "seed_789" / "metrics.jsonl"
  path.write_text(json.dumps({"step": 1000, "eval/return_mean": 5.0}) + "\n")
  out = tmp_path / "out"
  assert _report(tmp_path / "ablate", out=out, reps=100) == 1
  err = capsys.readouterr().err
  assert "nodp: seed 456 no evaluation" in err and "joint: seed 789 unfinished" in err
  assert not (out / "ablations.md").exists()
  assert _report(tmp_path / "ablate", out=out, reps=100, allow_missing=True) == 0
  md = (out / "ablations.md").read_text()
  assert "Missing seeds" in md and "456 (no evaluation)" in md and "789 (unfinished" in md
  assert "(n=4 of 5)" in md
  rows = {r["variant"]: r for r in csv.DictReader(open(out / "ablations.csv"))}
  assert rows["nodp"]["pairs"] == "3"  # only seeds both variants finished are paired


def test_report_writes_table5_beside_table4_with_its_own_bonferroni(tmp_path):
  C = A - np.array([300.0, 250.0, 320.0, 280.0, 310.0])
  finals = {"joint": dict(zip(SEEDS, A)), "nodp": dict(zip(SEEDS, B)),
            "ppo_stack": dict(zip(SEEDS, C)), "sac_stack": dict(zip(SEEDS, B + 5.0))}
  _fake_ablation(tmp_path / "ablate", finals)
  out = tmp_path / "out"
  assert _report(tmp_path / "ablate", out=out, reps=500) == 0
  t4 = {r["variant"]: r for r in csv.DictReader(open(out / "ablations.csv"))}
  t5 = {r["variant"]: r for r in csv.DictReader(open(out / "baselines.csv"))}
  assert list(t4) == ["nodp", "joint"] and list(t5) == ["joint", "ppo_stack", "sac_stack"]  # paper orders
  t = stats.paired_test(C, A)
  assert float(t5["ppo_stack"]["t"]) == pytest.approx(t.t)
  assert float(t5["ppo_stack"]["p_bonferroni"]) == pytest.approx(min(1.0, 2 * t.p))  # 2 baselines compared
  assert float(t4["nodp"]["p_bonferroni"]) == pytest.approx(stats.paired_test(B, A).p)  # 1 variant compared
  md = (out / "baselines.md").read_text()
  assert "(paper Table 5)" in md and "| Method | Take Cover | Time (h) |" in md
  assert f"| PPO (4-frame stack) | {C.mean():.1f} ± {C.std(ddof=1):.1f} | 2.00 |" in md
  assert "NoDP" not in md and "PPO" not in (out / "ablations.md").read_text()
  assert (out / "baselines.png").stat().st_size > 0


def test_report_puts_one_column_per_environment(tmp_path):
  _fake_ablation(tmp_path / "tc", {"joint": dict(zip(SEEDS, A)), "ppo_stack": dict(zip(SEEDS, B))})
  _fake_ablation(tmp_path / "cr", {"joint": dict(zip(SEEDS, B)), "ppo_stack": dict(zip(SEEDS, A))},
                 env="carracing")
  roots = (tmp_path / "tc", tmp_path / "cr")
  assert _report(*roots, reps=100) == 2  # several environments need --out
  assert _report(*roots, reps=100, out=tmp_path / "out") == 0
  md = (tmp_path / "out" / "baselines.md").read_text()
  assert "| Method | Take Cover | CarRacing | Time (h) |" in md
  assert (f"| PPO (4-frame stack) | {B.mean():.1f} ± {B.std(ddof=1):.1f} | {A.mean():.1f} ± {A.std(ddof=1):.1f} "
          f"| 4.00 |") in md
  assert "### Take Cover" in md and "### CarRacing" in md
  rows = list(csv.DictReader(open(tmp_path / "out" / "baselines.csv")))
  assert [(r["env"], r["variant"]) for r in rows] == [("takecover", "joint"), ("takecover", "ppo_stack"),
                                                      ("carracing", "joint"), ("carracing", "ppo_stack")]
  assert not (tmp_path / "out" / "ablations.md").exists()  # no LFA variant besides joint
  assert _report(tmp_path / "tc", tmp_path / "tc", out=tmp_path / "o2") == 2


# ----------------------------------------------------------------------------- returns from final evaluations

EPISODES = 4
FINAL = f"greedy_{EPISODES}"


def _fake_final_eval(wd: Path, name: str, means: dict, env_steps=2000, spread=5.0) -> dict:
  """<wd>/final_eval/<name>.json as bin/evaluate.py --all_seeds writes it: per training seed, episodes around `means`.

  Returns {seed: per-episode returns}."""
  from lfa_jax.run import evaluate
  policy, episodes, seed_set = evaluate.parse_final_eval_name(name)
  offsets = np.linspace(-spread, spread, episodes)
  returns = {s: (m + offsets * (1 + (s % 7))).tolist() for s, m in means.items()}
  random = policy == "random"
  doc = {"policy": policy, "episodes": episodes, "seed_set": seed_set, "max_steps": 100_000, "seeds": list(means),
         "complete": True, "checkpoint_steps": {str(s): None if random else 3 for s in means},
         "results": {str(s): {"checkpoint_step": None if random else 3, "env_steps": None if random else env_steps,
                              "source": "fake", "episode_seeds": [s * 1000 + 500_000 + j for j in range(episodes)],
                              "returns": r, "mean": float(np.mean(r)), "std": float(np.std(r))}
                     for s, r in returns.items()}}
  (wd / "final_eval").mkdir(exist_ok=True)
  (wd / "final_eval" / f"{name}.json").write_text(json.dumps(doc))
  return returns


def _final_eval_ablation(root: Path, total=2000):
  """joint and ppo_stack (its seeds.json in another order) with last evals unlike their final evaluations, and
  joint's sampled and random policies: the per-seed returns of each file, {row: [seed means in SEEDS order]}."""
  C = A - np.array([300.0, 250.0, 320.0, 280.0, 310.0])
  _fake_ablation(root, {"joint": dict(zip(SEEDS, A)), "ppo_stack": dict(zip(SEEDS[::-1], C[::-1]))}, total=total)
  wanted = {"joint": A + 7.0, "ppo_stack": C - 11.0, "joint:sample_4": A - np.array([20.0, 35.0, 15.0, 40.0, 22.0]),
            "joint:random_4": np.array([100.0, 130.0, 90.0, 115.0, 105.0])}
  files = {"joint": (root / "joint", FINAL), "ppo_stack": (root / "ppo_stack", FINAL),
           "joint:sample_4": (root / "joint", "sample_4"), "joint:random_4": (root / "joint", "random_4")}
  means = {}
  for row, (wd, name) in files.items():
    by_seed = dict(zip(SEEDS, wanted[row]))
    order = SEEDS[::-1] if row == "ppo_stack" else SEEDS  # the file in that variant's seed order
    returns = _fake_final_eval(wd, name, {s: by_seed[s] for s in order}, total)
    means[row] = np.array([np.mean(returns[s]) for s in SEEDS])
  return means


EXTRA = ["joint:sample_4=LFA (sampled policy)", "joint:random_4=Uniform random"]


def test_report_reads_final_evaluations_and_extra_rows_with_independent_statistics(tmp_path):
  from scipy import stats as sps
  means = _final_eval_ablation(tmp_path / "ablate")
  out = tmp_path / "out"
  assert _report(tmp_path / "ablate", out=out, reps=500, returns=f"final_eval:{FINAL}", extra_rows=EXTRA) == 0
  rows = {r["variant"]: r for r in csv.DictReader(open(out / "baselines.csv"))}
  assert list(rows) == ["joint", "ppo_stack", "joint:sample_4", "joint:random_4"]
  assert {r["returns"] for r in rows.values()} == {f"final_eval:{FINAL}", "final_eval:sample_4", "final_eval:random_4"}
  joint = means["joint"]
  assert float(rows["joint"]["mean"]) == pytest.approx(joint.mean()) and joint.mean() != pytest.approx(A.mean())
  assert float(rows["joint"]["std"]) == pytest.approx(joint.std(ddof=1))
  assert float(rows["joint"]["iqm"]) == pytest.approx(np.sort(joint)[1:4].mean())
  m = 3  # comparisons against joint in this table: ppo_stack and the two extra rows
  for row in ("ppo_stack", "joint:sample_4", "joint:random_4"):
    x = means[row]  # paired with joint by training seed (ppo_stack's files list the seeds in another order)
    res = sps.ttest_rel(x, joint)
    d = x - joint
    lo, hi = sps.t.interval(0.95, len(d) - 1, loc=d.mean(), scale=d.std(ddof=1) / np.sqrt(len(d)))
    r = rows[row]
    assert int(r["pairs"]) == 5 and float(r["diff"]) == pytest.approx(d.mean())
    assert float(r["t"]) == pytest.approx(res.statistic) and float(r["p"]) == pytest.approx(res.pvalue)
    assert float(r["p_bonferroni"]) == pytest.approx(min(1.0, m * res.pvalue))
    assert (float(r["diff_low"]), float(r["diff_high"])) == pytest.approx((lo, hi))
    assert float(r["cohens_d"]) == pytest.approx(d.mean() / d.std(ddof=1))
    assert float(r["mean"]) == pytest.approx(x.mean())
  md = (out / "baselines.md").read_text()
  assert ("Final evaluation return per seed: the mean return of its 4-episode greedy (deterministic) evaluation of "
          "its final params (the latest checkpoint) on its 'dev' seeds, the tuning episodes, disjoint from the checkpoint-selection "
          f"seeds (`<variant>/final_eval/{FINAL}.json`, bin/evaluate.py --all_seeds)") in md
  assert "its last `eval/return_mean`" not in md and "in-training `eval/return_mean`" in md
  assert f"| LFA (sampled policy) | {means['joint:sample_4'].mean():.1f} ± " in md
  assert "| Uniform random | 5 |" in md and "Bonferroni-corrected for the 3 comparison(s)" in md
  assert "Uniform random: joint's 4-episode evaluation of a uniformly random policy" in md
  assert not (out / "ablations.md").exists()  # no LFA variant besides joint: the extra rows of joint are Table 5's


def test_report_final_evaluation_errors_name_the_command(tmp_path, capsys):
  root = tmp_path / "ablate"
  _final_eval_ablation(root)
  returns = f"final_eval:{FINAL}"
  path = root / "ppo_stack" / "final_eval" / f"{FINAL}.json"
  # FINAL has no set in its name (written before the dev set existed): the command rewrites that file on dev.
  command = (f"python bin/evaluate.py --workdir {root / 'ppo_stack'} --all_seeds --policy greedy --episodes 4 "
             f"--seed_set dev --out {path}")
  doc = json.loads(path.read_text())
  del doc["results"]["456"]
  path.write_text(json.dumps(doc))
  assert _report(root, out=tmp_path / "o", reps=100, returns=returns) == 2
  err = capsys.readouterr().err
  assert "has no seed(s) [456]" in err and f"complete it with `{command}`" in err
  path.unlink()
  assert _report(root, out=tmp_path / "o", reps=100, returns=returns) == 2
  assert f"no final evaluation {path}: write it with `{command}`" in capsys.readouterr().err
  (root / "joint" / "final_eval" / "random_4.json").unlink()
  assert _report(root, out=tmp_path / "o", reps=100, returns=returns, variants=["joint"], extra_rows=EXTRA) == 2
  assert ("write it with `python bin/evaluate.py --workdir " + str(root / "joint") +
          " --all_seeds --policy random --episodes 4 --seed_set dev --out "
          + str(root / "joint" / "final_eval" / "random_4.json") + "`") in capsys.readouterr().err
  assert not (tmp_path / "o").exists()  # nothing written


@pytest.mark.parametrize("kwargs, message", [
    ({"extra_rows": EXTRA}, "--extra_rows are final evaluations"),
    ({"returns": "final_eval:best_4"}, "'best_4' is not a final evaluation name"),
    ({"returns": "last"}, "--returns must be 'last_eval'"),
    ({"returns": f"final_eval:{FINAL}", "extra_rows": ["joint-sample_4"]}, "expected <variant>:<policy>_<episodes>"),
    ({"returns": f"final_eval:{FINAL}", "extra_rows": ["nope:sample_4"]}, "no variant folder"),
    ({"returns": f"final_eval:{FINAL}", "extra_rows": ["joint:sample_4", "joint:sample_4=x"]}, "twice"),
])
def test_report_refuses_bad_returns_and_extra_rows(tmp_path, capsys, kwargs, message):
  _final_eval_ablation(tmp_path / "ablate")
  assert _report(tmp_path / "ablate", out=tmp_path / "o", reps=100, **kwargs) == 2
  assert message in capsys.readouterr().err


def test_report_final_evaluation_of_unfinished_params_is_a_missing_seed(tmp_path, capsys):
  root = tmp_path / "ablate"
  _final_eval_ablation(root)
  path = root / "joint" / "final_eval" / f"{FINAL}.json"
  doc = json.loads(path.read_text())
  doc["results"]["789"]["env_steps"] = 1000
  path.write_text(json.dumps(doc))
  kwargs = {"out": tmp_path / "o", "reps": 100, "returns": f"final_eval:{FINAL}", "extra_rows": EXTRA}
  assert _report(root, **kwargs) == 1
  assert "joint: seed 789 unfinished, final params at env step 1000 of 2000" in capsys.readouterr().err
  assert _report(root, allow_missing=True, **kwargs) == 0
  rows = {r["variant"]: r for r in csv.DictReader(open(tmp_path / "o" / "baselines.csv"))}
  assert rows["joint"]["n"] == "4" and rows["ppo_stack"]["pairs"] == "4" and rows["joint:random_4"]["pairs"] == "4"


def test_bin_report_passes_returns_and_extra_rows(tmp_path):
  import subprocess
  import sys
  means = _final_eval_ablation(tmp_path / "ablate")
  root = Path(__file__).resolve().parents[2]
  done = subprocess.run([sys.executable, str(root / "bin" / "report.py"), str(tmp_path / "ablate"), "--out",
                         str(tmp_path / "o"), "--reps", "100", "--returns", f"final_eval:{FINAL}",
                         "--extra_rows", ",".join(EXTRA)], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-2000:]
  md = (tmp_path / "o" / "baselines.md").read_text()
  assert f"| LFA (sampled policy) | {means['joint:sample_4'].mean():.1f} ± " in md and "| Uniform random |" in md


def _fake_merged_run(root: Path, finals: dict, total=2000, env="takecover", algo="lfa", variant="joint"):
  """A bin/merge.py folder of pieces trained apart: seed 11 alone on one machine, 22 and 33 together on another."""
  root.mkdir(parents=True)
  seeds = list(finals)
  machine = {11: "Intel Xeon, 2 cores; flags: amx_bf16; native bf16", 22: "AMD EPYC, 2 cores; NO native bf16",
             33: "AMD EPYC, 2 cores; NO native bf16"}
  dtype = {11: "bfloat16", 22: "float32", 33: "float32"}
  row = variant if algo == "lfa" else algo
  (root / "seeds.json").write_text(json.dumps({"seeds": seeds}))
  (root / "config.json").write_text(json.dumps(_saved(env, row, total, seeds[0], net={"compute_dtype": "bfloat16"})))
  pieces = [{"workdir": "packs/s11", "seeds": [11], "wall_s": 3600.0,
             "starts": [{"machine": machine[11], "stage": "collect"}, {"machine": machine[11], "stage": "joint"}]},
            {"workdir": "packs/s22_33", "seeds": [22, 33], "wall_s": 5400.0,
             "starts": [{"machine": machine[22], "stage": "collect"}]}]
  (root / "summary.json").write_text(json.dumps({"algo": algo, "variant": variant, "wall_s": 9000.0,
                                                 "total_steps": total, "seeds": seeds, "seed_exec": "loop",
                                                 "backend": "cpu", "merged_from": pieces}))
  for s, v in finals.items():
    (root / f"seed_{s}").mkdir()
    (root / f"seed_{s}" / "config.json").write_text(json.dumps(_saved(env, row, total, s, net={"compute_dtype": dtype[s]},
                                                                      log={"machine": machine[s]})))
    recs = [{"step": 1000, "eval/return_mean": v / 2}, {"step": total, "eval/return_mean": v}]
    (root / f"seed_{s}" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_report_reads_one_merged_run_folder_as_one_variant_with_its_seeds_runs(tmp_path):
  from scipy import stats as sps
  from lfa_jax.run import evaluate, evaluation
  greedy, sample, rand = (evaluate.final_eval_name(p, EPISODES, "report") for p in ("greedy", "sample", "random"))
  run = tmp_path / "results" / "takecover" / "headline"
  _fake_merged_run(run, {11: 800.0, 22: 700.0, 33: 760.0})
  wanted = {greedy: [820.0, 690.0, 745.0], sample: [700.0, 650.0, 720.0], rand: [310.0, 330.0, 300.0]}
  means = {n: np.array([np.mean(r) for r in _fake_final_eval(run, n, dict(zip((11, 22, 33), m))).values()])
           for n, m in wanted.items()}
  version = getattr(evaluation, "SEED_SET_VERSION", None)
  for n in wanted:  # written as today's bin/evaluate.py writes them: with the version of the seed-set names
    path = run / "final_eval" / f"{n}.json"
    path.write_text(json.dumps(dict(json.loads(path.read_text()), seed_set_version=version)))
  out = tmp_path / "out"
  extra = [f"joint:{sample}=LFA (sampled policy)", f"joint:{rand}=Uniform random"]
  assert _report(run, out=out, reps=500, returns=f"final_eval:{greedy}", extra_rows=extra) == 0
  assert sorted(p.name for p in out.iterdir()) == ["report.csv", "report.md", "report.png"]
  rows = {r["variant"]: r for r in csv.DictReader(open(out / "report.csv"))}
  assert list(rows) == ["joint", f"joint:{sample}", f"joint:{rand}"]
  g = means[greedy]
  assert g.mean() != pytest.approx(np.mean([800.0, 700.0, 760.0]))  # the final evaluations, not the last evals
  lo, hi = sps.t.interval(0.95, 2, loc=g.mean(), scale=g.std(ddof=1) / np.sqrt(3))
  assert (float(rows["joint"]["mean"]), float(rows["joint"]["std"])) == pytest.approx((g.mean(), g.std(ddof=1)))
  assert (float(rows["joint"]["ci_low"]), float(rows["joint"]["ci_high"])) == pytest.approx((lo, hi))
  assert rows["joint"]["seeds"] == "11 22 33" and float(rows["joint"]["time_h"]) == pytest.approx(2.5)
  for name in (sample, rand):
    res = sps.ttest_rel(means[name], g)
    assert float(rows[f"joint:{name}"]["p"]) == pytest.approx(res.pvalue)
    assert float(rows[f"joint:{name}"]["p_bonferroni"]) == pytest.approx(min(1.0, 2 * res.pvalue))
  md = (out / "report.md").read_text()
  assert md.startswith("# Final returns over training seeds on Take Cover\n") and "paper" not in md.split("\n")[0]
  assert "one run folder each" in md and "bin/ablate.py" not in md
  assert f"(`final_eval/{sample}.json`)" in md and "joint/final_eval" not in md  # the run's own folder
  assert f"| LFA (joint) | {g.mean():.1f} ± {g.std(ddof=1):.1f} | 2.50 |" in md
  assert "| 11 | 1.00 | Intel Xeon, 2 cores; flags: amx_bf16; native bf16 | bfloat16 |" in md
  assert "| 22 | 1.50 (with seeds 33) | AMD EPYC, 2 cores; NO native bf16 | float32 |" in md
  assert "| 33 | 1.50 (with seeds 22) | AMD EPYC, 2 cores; NO native bf16 | float32 |" in md


def test_report_of_one_run_folder_alone_and_its_mistakes(tmp_path, capsys):
  run = tmp_path / "ppo"
  _fake_merged_run(run, {11: 500.0, 22: 450.0, 33: 520.0}, algo="ppo_stack", variant=None)
  assert report.run_variant_name(run) == "ppo_stack"
  assert _report(run, out=tmp_path / "o", reps=200) == 0  # one row, its last evaluations, no comparison
  rows = list(csv.DictReader(open(tmp_path / "o" / "report.csv")))
  assert [(r["variant"], r["n"]) for r in rows] == [("ppo_stack", "3")]
  assert float(rows[0]["mean"]) == pytest.approx(np.mean([500.0, 450.0, 520.0]))
  assert "| PPO (4-frame stack) | 490.0 ± " in (tmp_path / "o" / "report.md").read_text()
  _fake_ablation(tmp_path / "ablate", {"joint": dict(zip(SEEDS, A)), "nodp": dict(zip(SEEDS, B))}, env="carracing")
  assert _report(run, tmp_path / "ablate", out=tmp_path / "o2", reps=100) == 2
  assert "give either ablation folders or run folders" in capsys.readouterr().err
  assert _report(run, out=tmp_path / "o3", reps=100, variants=["joint"]) == 2
  assert "is one run, variant ppo_stack" in capsys.readouterr().err
  assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()
