"""Evaluation episode sets: select, dev and report never share a seed with each other, the health frames or
training, in a run or across the protocol's training seeds, and bin/evaluate.py says which set it used."""

import itertools
import json
import subprocess
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp
import pytest
from flax import serialization

from lfa_jax import agents
from lfa_jax.agents import lfa_health as health
from lfa_jax.config import default_config
from lfa_jax.presets import load_config_file
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluation, export, layout
from lfa_jax.run import seeds as seeds_lib

ROOT = Path(__file__).resolve().parents[2]
# The tuning seeds every run so far used, and the fresh seeds docs/protocol.md names for the headline runs.
TUNING_SEEDS = (0, 42, 123, 456, 789)
FRESH_SEEDS = (11, 22, 33, 44, 55)


def _seed_config(seed: int):
  c = default_config()
  c.seed = seed
  return c


def _sets_of(seed: int, episodes: int, num_envs: int) -> dict[str, set[int]]:
  """Every env seed a run of training seed `seed` uses, by purpose: training, the three episode sets, health."""
  c = _seed_config(seed)
  sets = {name: set(evaluation.env_seeds(c, name, episodes)) for name in evaluation.SEED_SETS}
  sets["train"] = {seeds_lib.train_env_seed(c, i) for i in range(num_envs)}
  sets["health"] = set(health.health_seeds(seed, num_envs))
  return sets


@pytest.mark.parametrize("episodes", [10, 100, 1000])
def test_every_set_is_apart_from_every_other_within_and_across_the_protocols_seeds(episodes):
  """select, dev, report, health and training seeds: pairwise disjoint over all ten training seeds."""
  num_envs = max(default_config().train.num_envs, 64)
  used = {(seed, name): seeds for seed in TUNING_SEEDS + FRESH_SEEDS
          for name, seeds in _sets_of(seed, episodes, num_envs).items()}
  for (a, sa), (b, sb) in itertools.combinations(used.items(), 2):
    assert not sa & sb, (a, b, sorted(sa & sb)[:3])
  for (seed, name), seeds in used.items():
    want = episodes if name in evaluation.SEED_SETS else num_envs
    assert len(seeds) == want, (seed, name)


def test_dev_is_the_old_report_set_and_report_is_new():
  """dev keeps the seeds every figure so far was measured on; report is s * 1000 + O + 2,000,000 + j."""
  c = _seed_config(0)
  offset = c.eval.seed_offset
  assert evaluation.env_seeds(c, "dev", 3) == [offset + 500_000 + j for j in range(3)]
  assert evaluation.env_seeds(c, "report", 3) == [offset + 2_000_000 + j for j in range(3)]
  assert evaluation.env_seeds(c, "select", 3) == [offset + j for j in range(3)]
  # The committed Take Cover evaluation (labelled 'report' when it was written, 'dev' since) ran on exactly the
  # dev seeds.
  committed = ROOT / "results" / "takecover" / "cpu_predlr3_s0"
  doc = json.loads((committed / "eval_100_final.json").read_text())
  run = ckpt_lib.load_config(committed)
  assert doc["seed_set"] == "dev" and doc["seed_set_version"] == evaluation.SEED_SET_VERSION
  assert doc["seeds"] == evaluation.env_seeds(run, "dev", 100)
  assert not set(doc["seeds"]) & set(evaluation.env_seeds(run, "report", 100))


def test_recorded_seed_set_reads_labels_by_when_they_were_written():
  version = evaluation.SEED_SET_VERSION
  assert evaluation.recorded_seed_set({"seed_set": "report"}) == "dev"  # written before dev existed
  assert evaluation.recorded_seed_set({"seed_set": "report", "seed_set_version": version}) == "report"
  for label in ("select", "explicit", "dev"):
    assert evaluation.recorded_seed_set({"seed_set": label}) == label
    assert evaluation.recorded_seed_set({"seed_set": label, "seed_set_version": version}) == label


@pytest.mark.parametrize("spec", ["smoke", "smoke,ppo_stack"])
def test_the_training_loop_evaluates_every_seed_on_its_select_seeds(tmp_path, monkeypatch, spec):
  """The in-training evaluations, which choose the best checkpoint, run on each seed's 'select' set."""
  from lfa_jax import agents
  from lfa_jax.data import framestack
  from lfa_jax.run import loop
  c = load_config_file(spec)
  c.net.channels, c.net.hidden = (8, 16), 32
  c.eval.episodes, c.eval.health_frames = 3, 0
  seen = []

  def recording(*args, **kwargs):  # evaluation.evaluate(params, env_fn, seeds, ...) and evaluate_stacked(act, ...)
    seeds = args[2] if "stack" not in spec else args[3]
    seen.append(list(seeds))
    return [0.0] * len(seeds)
  monkeypatch.setattr(evaluation, "evaluate", recording)
  monkeypatch.setattr(framestack, "evaluate_stacked", recording)
  t = loop.Loop(agents.make_agent, c, str(tmp_path / "run"), seeds=[0, 42], progress=False)
  try:
    t.evaluate()
  finally:
    t._close()  # pylint: disable=protected-access
  assert seen == [evaluation.env_seeds(loop_config, "select") for loop_config in t.agent.configs]
  assert [sc.seed for sc in t.agent.configs] == [0, 42] and seen[0] != seen[1]


def test_seed_sets_refuse_bad_requests():
  c = default_config()
  with pytest.raises(ValueError, match="unknown evaluation seed set"):
    evaluation.env_seeds(c, "final")
  for name in evaluation.SEED_SETS:
    with pytest.raises(ValueError, match="1 to"):
      evaluation.env_seeds(c, name, evaluation.MAX_EPISODES + 1)
  # At the largest count the sets still do not overlap within a run.
  big = [set(evaluation.env_seeds(c, name, evaluation.MAX_EPISODES)) for name in evaluation.SEED_SETS]
  assert all(not a & b for a, b in itertools.combinations(big, 2))


def _exported_agent(folder: Path):
  """A params-only folder (as `export.export_params` writes) of a freshly initialised smoke agent."""
  c = load_config_file("smoke")
  state = agents.module("lfa").build_state(c)
  ckpt_lib.write_config(folder, c)
  saver = ocp.StandardCheckpointer()
  saver.save((folder / layout.PARAMS_DIR).absolute(), serialization.to_state_dict(jax.device_get(state.params)))
  saver.wait_until_finished()
  return c


def _evaluate(folder: Path, *flags: str) -> tuple[subprocess.CompletedProcess, dict]:
  out = folder / f"eval{len(list(folder.glob('eval*.json')))}.json"
  done = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate.py"), "--workdir", str(folder / "agent"),
                         "--episodes", "3", "--out", str(out), *flags], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-3000:]
  return done, json.loads(out.read_text())


def test_evaluate_defaults_to_dev_and_evaluates_report_only_when_asked(tmp_path):
  c = _exported_agent(tmp_path / "agent")
  agent = export.load_agent(agents, tmp_path / "agent")
  assert agent.eval_seeds(3) == evaluation.env_seeds(c, "dev", 3)  # tuning episodes are the default
  assert agent.eval_seeds(3, "select") == evaluation.env_seeds(c, "select", 3)
  done, summary = _evaluate(tmp_path)
  dev = evaluation.env_seeds(c, "dev", 3)
  assert summary["seed_set"] == "dev" and summary["seeds"] == dev
  assert summary["seed_set_version"] == evaluation.SEED_SET_VERSION
  assert evaluation.recorded_seed_set(summary) == "dev"
  assert f"dev seeds {dev[0]}..{dev[-1]}, the tuning episodes" in done.stdout
  done, summary = _evaluate(tmp_path, "--seed_set", "report")
  report = evaluation.env_seeds(c, "report", 3)
  assert summary["seed_set"] == "report" and summary["seeds"] == report and not set(report) & set(dev)
  assert evaluation.recorded_seed_set(summary) == "report"  # versioned: the fresh set, not the old name of dev
  assert f"report seeds {report[0]}..{report[-1]}, fresh episodes for a frozen preset's final figure" in done.stdout


def test_evaluate_help_says_report_is_for_a_frozen_presets_final_claims():
  done = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate.py"), "--helpfull"], capture_output=True,
                        text=True, timeout=300)
  text = " ".join(done.stdout.split())
  assert "--seed_set: <select|dev|report>" in text and "(default: 'dev')" in text
  assert "'report' (fresh episodes, for the final claims of a frozen preset only" in text
