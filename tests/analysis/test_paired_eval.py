"""scripts/paired_eval.py: episodes paired by seed, and files whose episodes are not pairs refused."""

import json
import pathlib
import re
import subprocess
import sys

import numpy as np

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "paired_eval.py"


def _eval_file(path, seeds, returns, policy="greedy", env="takecover"):
  path.write_text(json.dumps({"env": env, "policy": policy, "seed_set": "report", "seeds": seeds,
                              "returns": returns, "episodes": len(seeds)}))
  return str(path)


def _run(*args):
  return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120)


def test_pairs_episodes_by_seed_whatever_their_order(tmp_path):
  rng = np.random.default_rng(0)
  seeds = list(range(100, 130))
  a = rng.normal(600, 300, len(seeds))
  b = a - 50 + rng.normal(0, 40, len(seeds))
  order = rng.permutation(len(seeds))  # B lists the same episodes in another order, plus one A lacks
  fa = _eval_file(tmp_path / "a.json", seeds, a.tolist())
  fb = _eval_file(tmp_path / "b.json", [seeds[i] for i in order] + [999], [b[i] for i in order] + [1e6])
  done = _run(fa, fb)
  assert done.returncode == 0, done.stderr
  d = a - b
  line = done.stdout.strip().splitlines()[-1]
  assert f"over {len(seeds)} shared episode seeds: {d.mean():.1f} " in line
  assert f"standard error {d.std(ddof=1) / np.sqrt(len(d)):.1f}" in line
  assert float(re.search(r"correlation (-?[\d.]+)", line).group(1)) == round(np.corrcoef(a, b)[0, 1], 2)


def test_refuses_files_evaluated_differently_or_without_shared_seeds(tmp_path):
  fa = _eval_file(tmp_path / "a.json", [1, 2, 3], [10.0, 20.0, 30.0])
  sampled = _eval_file(tmp_path / "s.json", [1, 2, 3], [11.0, 19.0, 33.0], policy="sample")
  apart = _eval_file(tmp_path / "c.json", [7, 8, 9], [11.0, 19.0, 33.0])
  (tmp_path / "bad.json").write_text("{\"returns\": [1]}")
  for other, why in ((sampled, "evaluated differently"), (apart, "share 0 episode seeds"),
                     (str(tmp_path / "bad.json"), "is not an evaluation file"),
                     (str(tmp_path / "missing.json"), "cannot read")):
    done = _run(fa, other)
    assert done.returncode != 0 and why in done.stderr, (why, done.stderr)
