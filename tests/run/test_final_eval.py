"""Per-seed final evaluations of a multi-seed workdir (`evaluate.evaluate_all_seeds`, bin/evaluate.py --all_seeds):
every seed's latest checkpoint, each equal to a single-seed evaluation on the same episode seeds."""

import json
import subprocess
import sys
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

from lfa_jax import agents
from lfa_jax import cli
from lfa_jax.presets import load_config_file
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluate, evaluation, loop
from lfa_jax.run import seeds as seeds_lib

ROOT = Path(__file__).resolve().parents[2]
SEEDS = (0, 42)
EPISODES = 3


def _tiny(spec: str):
  """The smoke config (LFA or a baseline) cut to a few rollouts, with small networks and 2-episode evaluations."""
  c = load_config_file(spec)
  c.seed = SEEDS[0]
  c.net.channels, c.net.hidden = (8, 16), 32
  c.eval.episodes, c.eval.health_frames = 2, 0
  c.log.checkpoint_every = 100_000
  if c.algo == "lfa":
    c.train.total_steps, c.train.pretrain_steps, c.train.pretrain_epochs = 1024, 512, 1
    c.train.rep_every, c.eval.every = 256, 512
  else:
    c.train.total_steps, c.eval.every = 512, 512
  return c


def _train(spec: str, workdir: Path) -> Path:
  loop.Loop(agents.make_agent, _tiny(spec), str(workdir), SEEDS, progress=False, seed_exec="loop").run()
  return workdir


def _append_perturbed_checkpoint(workdir: Path) -> tuple[int, int]:
  """Saves a checkpoint after the latest with other params and a low eval return: (best step, new latest step)."""
  config = ckpt_lib.load_config(workdir)
  single = agents.module(config.algo).build_state(config)
  target = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (len(SEEDS), *np.shape(a))), single)
  checkpointer = ckpt_lib.Checkpointer(workdir, create=False)
  try:
    latest = checkpointer.latest_step()
    state, host, _ = checkpointer.restore(target, latest, with_replay=False)
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(
        lambda a: a + 0.05 * rng.normal(size=np.shape(a)).astype(a.dtype) if np.issubdtype(a.dtype, np.floating)
        else a, jax.device_get(state.params))
    checkpointer.save(latest + 1, state.replace(params=params), host, eval_return=-1e9)
    best = checkpointer.best_step()
    assert checkpointer.latest_step() == latest + 1 and best != latest + 1
  finally:
    checkpointer.close()
  return best, latest + 1


@pytest.fixture(scope="module")
def lfa_run(tmp_path_factory):
  """A 2-seed LFA workdir of the real training loop whose latest checkpoint (other params) is not its best."""
  workdir = _train("smoke", tmp_path_factory.mktemp("final_eval") / "joint")
  best, latest = _append_perturbed_checkpoint(workdir)
  return workdir, best, latest


def _results(doc):
  return {int(s): r for s, r in doc["results"].items()}


@pytest.mark.parametrize("policy", ["greedy", "sample"])
def test_every_seed_equals_its_single_seed_evaluation_of_the_latest_checkpoint(lfa_run, policy, capsys):
  workdir, best, latest = lfa_run
  doc = evaluate.evaluate_all_seeds(agents, workdir, EPISODES, policy)
  path = workdir / "final_eval" / f"{policy}_{EPISODES}_dev.json"
  assert path == evaluate.final_eval_path(workdir, policy, EPISODES)
  assert json.loads(path.read_text()) == doc and not list(path.parent.glob("*.tmp"))  # written whole
  assert (doc["policy"], doc["episodes"], doc["seed_set"], doc["algo"]) == (policy, EPISODES, "dev", "lfa")
  assert doc["seeds"] == list(SEEDS) and doc["complete"]
  assert doc["checkpoint_steps"] == {str(s): latest for s in SEEDS} and latest != best  # final params, not the best
  out = capsys.readouterr().out
  differ = []
  for i, seed in enumerate(SEEDS):
    got = _results(doc)[seed]
    single = evaluate.evaluate_workdir(agents, str(workdir), step=latest, episodes=EPISODES, policy=policy, seed_index=i)
    want = evaluation.env_seeds(seeds_lib.seed_config(ckpt_lib.load_config(workdir), seed), "dev", EPISODES)
    assert got["episode_seeds"] == single["seeds"] == want
    chex.assert_shape(np.asarray(got["returns"]), (EPISODES,))
    np.testing.assert_array_equal(got["returns"], single["returns"])
    assert got["mean"] == pytest.approx(np.mean(got["returns"]))
    assert got["checkpoint_step"] == latest and got["env_steps"] == 1024 and f"seed {seed}" in got["source"]
    assert f"seed {seed}: return {got['mean']:.1f}" in out
    # The params are the latest checkpoint's, not the best's (the default step), acting by `policy`, not greedily.
    other = ({"policy": policy} if policy == "greedy" else {"step": latest, "policy": "greedy"})
    differ.append(got["returns"] != evaluate.evaluate_workdir(agents, str(workdir), episodes=EPISODES, seed_index=i,
                                                               **other)["returns"])
  assert any(differ)
  assert _results(doc)[0]["episode_seeds"] != _results(doc)[42]["episode_seeds"]  # each seed its own
  means = [_results(doc)[s]["mean"] for s in SEEDS]
  assert doc["mean"] == pytest.approx(np.mean(means)) and doc["std"] == pytest.approx(np.std(means, ddof=1))
  assert f"mean of 2 seed means {doc['mean']:.1f}" in out and f"wrote {path}" in out


def test_random_uses_the_greedy_episode_seeds_and_needs_no_params(lfa_run):
  workdir, _, latest = lfa_run
  doc = evaluate.evaluate_all_seeds(agents, workdir, EPISODES, "random")
  assert (workdir / "final_eval" / f"random_{EPISODES}_dev.json").exists()
  assert doc["checkpoint_steps"] == {str(s): None for s in SEEDS}
  for i, seed in enumerate(SEEDS):
    got = _results(doc)[seed]
    # The seeds the greedy evaluation of this training seed's agent runs on.
    assert got["episode_seeds"] == evaluate.load_agent(agents, workdir, latest, i).eval_seeds(EPISODES, "dev")
    single = evaluate.evaluate_random(workdir, EPISODES, seed_index=i)
    assert got["episode_seeds"] == single["seeds"]
    np.testing.assert_array_equal(got["returns"], single["returns"])


def test_a_second_run_keeps_matching_seeds_and_redoes_stale_ones(lfa_run, monkeypatch, capsys):
  workdir, _, latest = lfa_run
  path = evaluate.final_eval_path(workdir, "random", 2)
  first = evaluate.evaluate_all_seeds(agents, workdir, 2, "random")
  calls = []
  real = evaluate.evaluate_random
  monkeypatch.setattr(evaluate, "evaluate_random", lambda *a, **k: calls.append(a) or real(*a, **k))
  assert evaluate.evaluate_all_seeds(agents, workdir, 2, "random") == first and not calls  # nothing re-evaluated
  assert capsys.readouterr().out.count(f"kept from {path}") == 2
  stale = json.loads(path.read_text())
  stale["results"]["42"]["episode_seeds"] = [1, 2]
  stale["results"]["42"]["returns"] = [-5.0, -5.0]
  del stale["results"]["0"]  # as an interrupted run leaves it
  path.write_text(json.dumps(stale))
  again = evaluate.evaluate_all_seeds(agents, workdir, 2, "random")
  assert again == first and len(calls) == 2
  # A file made on another environment (or with another cap, policy, ...) keeps nothing.
  other_env = dict(first, env="carracing")
  path.write_text(json.dumps(other_env))
  assert evaluate.evaluate_all_seeds(agents, workdir, 2, "random") == first and len(calls) == 4


def test_a_baseline_workdir_evaluates_every_seed_greedily(tmp_path):
  workdir = _train("smoke,ppo_stack", tmp_path / "ppo_stack")
  checkpointer = ckpt_lib.Checkpointer(workdir, create=False)
  latest = checkpointer.latest_step()
  checkpointer.close()
  doc = evaluate.evaluate_all_seeds(agents, workdir, 2, "greedy")
  assert doc["algo"] == "ppo_stack" and doc["checkpoint_steps"] == {str(s): latest for s in SEEDS}
  for i, seed in enumerate(SEEDS):
    single = evaluate.evaluate_workdir(agents, str(workdir), step=latest, episodes=2, seed_index=i)
    assert _results(doc)[seed]["episode_seeds"] == single["seeds"]
    np.testing.assert_array_equal(_results(doc)[seed]["returns"], single["returns"])
  with pytest.raises(ValueError, match="--policy sample is for LFA agents"):
    evaluate.evaluate_all_seeds(agents, workdir, 2, "sample")


@pytest.mark.parametrize("kwargs, named", [
    ({"step": 3}, "--step"), ({"seed_index": 1}, "--seed_index"), ({"video": "a.mp4"}, "--video"),
    ({"seeds": [1, 2]}, "--seeds"), ({"step": 3, "seed_index": 0}, "--step, --seed_index"),
])
def test_all_seeds_refuses_the_flags_of_one_seed(tmp_path, capsys, kwargs, named):
  status = cli.call(evaluate.evaluate_workdir, agents, str(tmp_path), all_seeds=True, **kwargs)
  assert status == 2
  assert f"--all_seeds cannot be combined with {named}:" in capsys.readouterr().err


def test_final_eval_names_and_commands():
  assert evaluate.final_eval_name("greedy", 100) == "greedy_100_dev"  # every new name says its set
  assert evaluate.final_eval_name("greedy", 100, "report") == "greedy_100_report"
  assert evaluate.final_eval_name("random", 100, "select") == "random_100_select"
  for name in ("greedy_100_dev", "sample_7_report", "random_100_select"):
    policy, episodes, seed_set = evaluate.parse_final_eval_name(name)
    assert evaluate.final_eval_name(policy, episodes, seed_set) == name
  # A name from before the dev set existed holds dev episodes (committed results keep it).
  assert evaluate.parse_final_eval_name("sample_100") == ("sample", 100, "dev")
  for bad in ("greedy", "best_100", "greedy_0", "greedy_010", "greedy_100_final", "greedy_x", "greedy_100_dev_dev"):
    with pytest.raises(ValueError, match="not a final evaluation name"):
      evaluate.parse_final_eval_name(bad)
  assert evaluate.final_eval_command("runs/ablate/joint", "greedy", 100) == (
      "python bin/evaluate.py --workdir runs/ablate/joint --all_seeds --policy greedy --episodes 100 --seed_set dev")


def test_bin_evaluate_passes_all_seeds(tmp_path):
  done = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate.py"), "--workdir", str(tmp_path), "--all_seeds",
                         "--seed_index", "0"], capture_output=True, text=True, timeout=300)
  assert done.returncode == 2 and "error: --all_seeds cannot be combined with --seed_index:" in done.stderr
  assert "Traceback" not in done.stderr


def test_the_report_reads_what_all_seeds_writes(lfa_run, tmp_path):
  """bin/report.py --returns final_eval:... --extra_rows on the files of a real workdir (joint and two other policies)."""
  import csv
  from lfa_jax.analysis import report
  workdir, _, _ = lfa_run
  docs = {p: evaluate.evaluate_all_seeds(agents, workdir, EPISODES, p) for p in ("greedy", "sample", "random")}
  out = tmp_path / "report"
  extra = [f"joint:sample_{EPISODES}_dev=Sampled", f"joint:random_{EPISODES}_dev=Random"]
  assert cli.call(report.write_report, [str(workdir.parent)], out=out, reps=100,
                  returns=f"final_eval:greedy_{EPISODES}_dev", extra_rows=extra) == 0
  rows = {r["variant"]: r for r in csv.DictReader(open(out / "baselines.csv"))}
  assert list(rows) == ["joint", f"joint:sample_{EPISODES}_dev", f"joint:random_{EPISODES}_dev"]
  for row, policy in zip(rows, docs):
    assert float(rows[row]["mean"]) == pytest.approx(docs[policy]["mean"])
    assert rows[row]["returns"] == f"final_eval:{policy}_{EPISODES}_dev"
  assert int(rows[f"joint:random_{EPISODES}_dev"]["pairs"]) == len(SEEDS)


def test_a_file_written_before_the_dev_set_is_read_as_dev(lfa_run):
  """Committed final evaluations are named <policy>_<episodes> and labelled 'report': their episodes are dev's."""
  from lfa_jax.analysis import report
  workdir, _, _ = lfa_run
  new = evaluate.evaluate_all_seeds(agents, workdir, 2, "random")
  old = {k: v for k, v in new.items() if k != "seed_set_version"}
  old["seed_set"] = "report"  # what --all_seeds wrote then, on the same (now dev) seeds
  legacy = workdir / "final_eval" / "random_2.json"
  legacy.write_text(json.dumps(old))
  try:
    finals, missing, source = report.load_final_eval(workdir, "random_2", list(SEEDS), 0)
    assert source["seed_set"] == "dev" and not missing
    assert finals == {s: pytest.approx(new["results"][str(s)]["mean"]) for s in SEEDS}
    # A file that says it holds the fresh report episodes is not taken for a dev one.
    legacy.write_text(json.dumps(dict(old, seed_set_version=evaluation.SEED_SET_VERSION)))
    with pytest.raises(ValueError, match="on the report seeds, not what its name says"):
      report.load_final_eval(workdir, "random_2", list(SEEDS), 0)
  finally:
    legacy.unlink()
