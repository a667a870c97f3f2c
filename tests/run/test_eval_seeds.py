"""Evaluation seed sets: checkpoint selection and reporting never share a seed, and bin/evaluate.py says which it used."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp
import pytest
from flax import serialization

from lfa_jax.analysis import health
from lfa_jax.config import default_config
from lfa_jax.presets import load_config_file
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluation, export
from lfa_jax.run import seeds as seeds_lib

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("seed", [0, 42, 123, 456, 789])
def test_selection_and_report_seeds_are_disjoint(seed):
  c = default_config()
  c.seed = seed
  select = evaluation.env_seeds(c, "select")
  assert len(select) == c.eval.episodes  # what the training loop evaluates on: the next test
  for episodes in (100, 1000):
    report = evaluation.env_seeds(c, "report", episodes)
    assert len(set(report)) == episodes and not set(report) & set(select)
    assert not set(report) & {seeds_lib.train_env_seed(c, i) for i in range(c.train.num_envs)}
    assert not set(report) & set(health.health_seeds(seed, c.train.num_envs))
  # Even a selection as long as the report stays apart from it.
  assert not set(evaluation.env_seeds(c, "select", 1000)) & set(evaluation.env_seeds(c, "report", 1000))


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
  with pytest.raises(ValueError, match="1 to"):
    evaluation.env_seeds(c, "report", evaluation.REPORT_SEED_SHIFT + 1)


def _exported_agent(folder: Path):
  """A params-only folder (as `export.export_params` writes) of a freshly initialised smoke agent."""
  c = load_config_file("smoke")
  state = export._target_params(c)  # pylint: disable=protected-access
  ckpt_lib.write_config(folder, c)
  saver = ocp.StandardCheckpointer()
  saver.save((folder / export.PARAMS_DIR).absolute(), serialization.to_state_dict(jax.device_get(state.params)))
  saver.wait_until_finished()
  return c


def test_evaluate_reports_the_seed_set(tmp_path):
  c = _exported_agent(tmp_path / "agent")
  agent = export.load_agent(tmp_path / "agent")
  assert agent.eval_seeds(3) == evaluation.env_seeds(c, "report", 3)  # reporting is the default
  assert agent.eval_seeds(3, "select") == evaluation.env_seeds(c, "select", 3)
  out = tmp_path / "eval.json"
  done = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate.py"), "--workdir", str(tmp_path / "agent"),
                         "--episodes", "3", "--out", str(out)], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-3000:]
  summary = json.loads(out.read_text())
  report = evaluation.env_seeds(c, "report", 3)
  assert summary["seed_set"] == "report" and summary["seeds"] == report
  assert not set(summary["seeds"]) & set(evaluation.env_seeds(c, "select"))
  assert f"report seeds {report[0]}..{report[-1]}, disjoint from the checkpoint-selection seeds" in done.stdout
