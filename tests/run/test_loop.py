"""The training loop end to end (`lfa_jax.run.loop`, LFA): the smoke config learns the toy task; runs resume
after kill -9; bad workdirs are refused; older-layout workdirs still evaluate but do not resume."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from lfa_jax import agents, hardware
from lfa_jax import config as config_lib
from lfa_jax.agents import lfa as lfa_agent
from lfa_jax.envs import toy
from lfa_jax.errors import ConfigKeyError
from lfa_jax.presets import load_config_file
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import export, metrics
from lfa_jax.run import layout, loop
from lfa_jax.run import seeds as seeds_lib

ROOT = Path(__file__).resolve().parents[2]


def _tiny(**overrides):
  """The smoke config cut to a few thousand steps: for plumbing, not learning."""
  c = load_config_file("smoke")
  c.train.total_steps = 3072
  c.train.pretrain_steps = 1024
  c.train.pretrain_epochs = 1
  c.train.rep_every = 256
  c.eval.every = 2048
  c.eval.episodes = 2
  c.log.checkpoint_every = 512
  for k, v in overrides.items():
    group, key = k.split(".")
    c[group][key] = v
  return c


def _train_returns(workdir):
  return [r["train/episode_return"] for r in layout.read_metrics(workdir) if "train/episode_return" in r]


def _loop(config, workdir, **kwargs) -> loop.Loop:
  """The training loop of `config` in `workdir`, started (restored) but not run."""
  return loop.Loop(agents.make_agent, config, str(workdir), progress=False, **kwargs)


# The toy task is learned by about 16k of the smoke config's 24,576 steps (train return 28 to 29 of
# 31.5 from there on), so the learning check stops at 16,384, its second evaluation.
LEARNING_STEPS = 16_384


@pytest.mark.slow
@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_smoke_config_learns_the_toy_task(tmp_path, compute_dtype, optimised_env):
  """Joint LFA must beat random (16 of 31.5) by a wide margin on a task a single frame cannot solve.

  bfloat16 is what the cpu configs compute in where the CPU (or an accelerator) has it natively: it
  must not cost the learning there. Where bf16 would be emulated the cpu configs compute in float32
  (`compute_dtype='auto'`), and the bf16 run, twice as slow and never used, is skipped; its numerics
  are checked against float32 layer by layer in tests/nets.
  """
  if compute_dtype == "bfloat16" and hardware.resolve_compute_dtype("auto") != "bfloat16":
    pytest.skip("bf16 is emulated on this CPU, where compute_dtype='auto' picks float32")
  wd = tmp_path / "joint"
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", f"{ROOT / 'configs' / 'experiment.py'}:smoke",
         "--workdir", str(wd), "--noprogress", f"--config.net.compute_dtype={compute_dtype}",
         f"--config.train.total_steps={LEARNING_STEPS}"]
  done = subprocess.run(cmd, env=optimised_env, capture_output=True, text=True, timeout=1200)
  assert done.returncode == 0, done.stderr[-2000:]
  summary, saved = layout.read_summary(wd), ckpt_lib.load_config(wd)
  seed = str(saved.seed)
  best, last = summary["best_eval"][seed], summary["last_eval"][seed]
  late = np.mean(_train_returns(wd)[-12:])
  random_return = toy.random_return()
  print(f"joint: best eval {best:.2f}, last eval {last:.2f}, late train return {late:.2f}, random {random_return}")
  assert summary["env_steps"] == LEARNING_STEPS and saved.net.compute_dtype == compute_dtype
  assert best > random_return + 5.0
  assert late > random_return + 4.0


def test_run_writes_logs_checkpoints_and_refuses_another_config(tmp_path):
  wd = tmp_path / "run"
  c = _tiny()
  summary = loop.train(agents.make_agent, c, str(wd), progress=False)
  assert summary["env_steps"] == 3072 and summary["stage"] == loop.DONE and not summary["stopped"]
  assert summary["seeds"] == [c.seed]
  saved = json.loads((wd / "config.json").read_text())
  assert saved["env_name"] == "toy" and saved["train"]["total_steps"] == 3072
  # The one layout, a single seed being S = 1: seeds.json, seed_<s>/ with its config and log, summary.json.
  assert layout.read_seeds(wd) == [c.seed]
  assert json.loads((wd / f"seed_{c.seed}" / "config.json").read_text())["seed"] == c.seed
  assert layout.metrics_path(wd) == wd / f"seed_{c.seed}" / metrics.METRICS_FILE
  assert not (wd / metrics.METRICS_FILE).exists()
  assert layout.read_summary(wd)["env_steps"] == 3072
  recs = layout.read_metrics(wd)
  assert any("eval/return_mean" in r for r in recs)
  assert any("pretrain/epoch" in r for r in recs)
  assert any("ppo/loss" in r and "rep/loss" in r for r in recs)
  assert ckpt_lib.Checkpointer(wd, create=False).latest_step() is not None
  # Evaluation needs only the workdir, and so do the exported params.
  agent = export.load_agent(agents, wd)
  result = agent.evaluate([5, 6])
  assert len(result["returns"]) == 2 and 0 <= result["mean"] <= 32
  out = export.export_params(agents, wd, tmp_path / "exported")
  again = export.load_agent(agents, out).evaluate([5, 6])
  assert again["returns"] == result["returns"]
  # The same workdir with another config is refused before anything is touched.
  before = sorted(p.name for p in (wd / "checkpoints").iterdir())
  other = _tiny(**{"loss.beta": 1.0})
  with pytest.raises(ckpt_lib.CheckpointError, match="loss.beta"):
    loop.train(agents.make_agent, other, str(wd), progress=False)
  assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == before


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
  """A finished `_tiny()` run (Stage 1 and 2, evaluations, several checkpoints); copy it before changing it."""
  wd = tmp_path_factory.mktemp("finished") / "run"
  loop.train(agents.make_agent, _tiny(), str(wd), progress=False)
  return wd


def _copy(wd, tmp_path) -> Path:
  out = tmp_path / "copy"
  shutil.copytree(wd, out)
  return out


def _steps(wd) -> list:
  ckpt = ckpt_lib.Checkpointer(wd, create=False)
  try:
    return ckpt.all_steps(), ckpt.latest_step(), ckpt.best_step()
  finally:
    ckpt.close()


def _close(t: loop.Loop) -> None:
  """Closes a loop that was started but not run (its envs, logs and checkpointer)."""
  t._close()  # pylint: disable=protected-access


def _evaluate_cli(*args):
  cmd = [sys.executable, str(ROOT / "bin" / "evaluate.py"), *map(str, args)]
  return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def _error_line(done) -> str:
  """The one `error: ...` line of a refused command (stderr has nothing else but absl's log lines)."""
  assert done.returncode == 2, done.stderr[-3000:]
  lines = [l for l in done.stderr.splitlines() if l.strip() and not l.startswith(("I", "W", "WARNING:", "INFO:"))]
  assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr[-3000:]
  assert "Traceback" not in done.stderr and "Event loop is closed" not in done.stderr
  return lines[0]


def test_evaluation_writes_a_video_of_frame_reconstruction_and_prediction(finished_run, tmp_path):
  import imageio.v2 as imageio
  from lfa_jax.run import evaluate
  path = tmp_path / "episode.mp4"
  summary = evaluate.evaluate_workdir(agents, str(finished_run), episodes=1, video=str(path))
  frames = imageio.mimread(path)
  h, w = np.asarray(frames[0]).shape[:2]
  assert len(frames) >= 2 and w == 3 * h, (len(frames), h, w)  # three square panels side by side
  assert np.isfinite(summary["returns"]).all()


def test_a_garbled_latest_checkpoint_is_refused_by_evaluation_and_skipped_by_a_resume(finished_run, tmp_path, caplog):
  wd = _copy(finished_run, tmp_path)
  steps, latest, best = _steps(wd)
  assert len(steps) >= 2
  from test_checkpoint import garble
  garble(wd / "checkpoints" / str(latest))  # 256 bytes XORed in the middle of a state file
  with pytest.raises(ckpt_lib.CheckpointError, match=rf"checkpoint {latest} .*corrupt"):
    export.load_agent(agents, wd, step=latest)
  line = _error_line(_evaluate_cli("--workdir", wd, "--step", latest))
  assert f"checkpoint {latest}" in line and "corrupt" in line
  c = _tiny(**{"train.total_steps": 4096})  # resume to go further
  with caplog.at_level("WARNING"):
    t = _loop(c, wd)
  try:
    previous = max(s for s in steps if s != latest)
    assert t.resumed_from == previous
    assert f"skipping checkpoint {latest}" in caplog.text
    assert latest not in t.checkpointer.all_steps()
    assert (wd / ckpt_lib.QUARANTINE_DIR).is_dir()
    assert np.all([np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(t.state.params)])
  finally:
    _close(t)


def test_a_finished_run_resumed_with_a_larger_budget_trains_on(finished_run, tmp_path):
  """train.total_steps may change on resume: a finished run given more steps continues Stage 2 to the new end."""
  wd = _copy(finished_run, tmp_path)
  before = layout.read_metrics(wd)
  summary = loop.train(agents.make_agent, _tiny(**{"train.total_steps": 4096}), str(wd), progress=False)
  assert summary["env_steps"] == 4096 and summary["stage"] == loop.DONE
  recs = layout.read_metrics(wd)
  assert recs[:len(before)] == before
  assert [r["step"] for r in recs if "ppo/loss" in r] == list(range(1024 + 512, 4097, 512))
  assert [r["step"] for r in recs if "eval/return_mean" in r] == [2048, 3072, 4096]


def test_a_garbled_best_checkpoint_is_refused_naming_its_step(finished_run, tmp_path):
  wd = _copy(finished_run, tmp_path)
  _, _, best = _steps(wd)
  from test_checkpoint import garble
  garble(wd / "checkpoints" / str(best))
  with pytest.raises(ckpt_lib.CheckpointError, match=rf"checkpoint {best} .*corrupt"):
    export.load_agent(agents, wd)  # the default: the best checkpoint


def test_evaluate_refuses_bad_arguments_and_a_corrupt_metrics_file_in_one_line(finished_run, tmp_path):
  wd = _copy(finished_run, tmp_path)
  assert "--episodes must be >= 1" in _error_line(_evaluate_cli("--workdir", wd, "--episodes", 0))
  assert "--episodes must be >= 1" in _error_line(_evaluate_cli("--workdir", wd, "--episodes", -3))
  assert "--seeds is empty" in _error_line(_evaluate_cli("--workdir", wd, "--seeds="))
  _, latest, _ = _steps(wd)
  (wd / "checkpoints" / str(latest) / "metrics" / "metrics").write_text('{"eval_return": 1')
  line = _error_line(_evaluate_cli("--workdir", wd))
  assert f"checkpoint {latest} has a corrupt metrics file" in line


def test_a_failed_first_start_leaves_the_workdir_untouched(tmp_path):
  wd = tmp_path / "run"
  with pytest.raises(ValueError, match="unknown environment"):
    loop.train(agents.make_agent, _with(env_name="no_such_env"), str(wd), progress=False)
  with pytest.raises(ValueError, match="unknown environment"):
    loop.train(agents.make_agent, _with(env_name="no_such_env"), str(wd), seeds=[0, 42], progress=False)
  with pytest.raises(ValueError, match="env.image_size must be divisible"):
    loop.train(agents.make_agent, _tiny(**{"env.image_size": 36}), str(wd), progress=False)
  assert not wd.exists() or not any(wd.iterdir())
  # A config.json left by an older version's failed start, with no checkpoint beside it, binds nothing.
  ckpt_lib.write_config(wd, _tiny(**{"loss.beta": 3.0}))
  t = _loop(_tiny(), wd)
  try:
    assert t.resumed_from is None
  finally:
    _close(t)
  assert json.loads((wd / "config.json").read_text())["loss"]["beta"] == _tiny().loss.beta


def _with(**top):
  c = _tiny()
  for k, v in top.items():
    c[k] = v
  return c


def _read_only_dir(tmp_path) -> Path:
  """A folder this process cannot create files in (root ignores permission bits, but not sysfs)."""
  if os.geteuid() != 0:
    d = tmp_path / "read_only"
    d.mkdir()
    d.chmod(0o555)
    return d
  if Path("/sys/kernel").is_dir():
    return Path("/sys/kernel")
  pytest.skip("no folder that root cannot write to")


def test_an_unwritable_checkpoints_folder_is_reported_at_start(tmp_path):
  wd = tmp_path / "run"
  wd.mkdir()
  (wd / "checkpoints").symlink_to(_read_only_dir(tmp_path), target_is_directory=True)
  tick = time.perf_counter()
  with pytest.raises(ckpt_lib.CheckpointError, match=r"checkpoints is not writable"):
    loop.train(agents.make_agent, _tiny(), str(wd), progress=False)
  assert time.perf_counter() - tick < 120
  assert not (wd / "config.json").exists() and not (wd / layout.SEEDS_FILE).exists()
  assert not (wd / metrics.METRICS_FILE).exists() and not list(wd.glob("seed_*"))


def _run_stages(t: loop.Loop, names, stop=None) -> None:
  """Runs the loop's stages named `names` from the one it is at, as `Loop.run` does, without closing it."""
  stop = loop.StopFlag() if stop is None else stop
  for stage in t._stages:  # pylint: disable=protected-access
    if stage.name not in names or t.host["stage"] != stage.name:
      continue
    if not t._run_stage(stage, stop, _NoBar()):  # pylint: disable=protected-access
      break


STAGE1 = (lfa_agent.STAGE_COLLECT, lfa_agent.STAGE_PRETRAIN)


def test_stage1_resumes_mid_epoch_from_its_checkpoints_exactly(tmp_path):
  """A crash during pre-training (no stop checkpoint, as kill -9) loses at most log.pretrain_checkpoint_every
  updates; the resumed Stage 1 ends with the params and log of an uninterrupted one."""
  c = _tiny(**{"train.pretrain_epochs": 2, "log.pretrain_checkpoint_every": 4})

  def stage1(wd, crash_after=None):
    t = _loop(c, wd)
    calls = [0]
    if crash_after is not None:
      step = t.agent.steps.pretrain_step

      def crashing(states, batch, active=None):
        calls[0] += 1
        if calls[0] > crash_after:
          raise RuntimeError("simulated crash")
        return step(states, batch, active=active)
      t.agent.steps.pretrain_step = crashing
    try:
      _run_stages(t, STAGE1)
      return t, jax.device_get(t.state.params)
    finally:
      _close(t)

  t_ref, ref = stage1(tmp_path / "ref")
  updates = t_ref.agent.host["pretrain_updates"]
  assert updates > 10 and t_ref.host["stage"] == lfa_agent.STAGE_JOINT
  with pytest.raises(RuntimeError, match="simulated crash"):
    stage1(tmp_path / "run", crash_after=10)  # mid-epoch 1, after the checkpoint at update 8
  t = _loop(c, tmp_path / "run")
  try:
    assert t.host["stage"] == lfa_agent.STAGE_PRETRAIN and t.agent.host["pretrain_updates"] == 8
    assert t.agent.host["pretrain_batch"] > 0
  finally:
    _close(t)
  t2, got = stage1(tmp_path / "run")
  assert t2.agent.host["pretrain_updates"] == updates
  for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  strip = lambda rs: [{k: v for k, v in r.items() if not (k.endswith("_s") or k.startswith("time/"))} for r in rs]
  assert strip(layout.read_metrics(tmp_path / "run")) == strip(layout.read_metrics(tmp_path / "ref"))
  assert [r["pretrain/epoch"] for r in layout.read_metrics(tmp_path / "run") if "pretrain/epoch" in r] == [1, 2]


def test_stage1_steps_on_pretrain_batch_pairs_and_stage2_on_rep_batch(tmp_path):
  """train.pretrain_batch sets the batch of Stage 1's updates only; each epoch is every full batch of it."""
  c = _tiny(**{"train.pretrain_batch": 24, "train.pretrain_epochs": 2})
  assert c.train.rep_batch == 64
  t = _loop(c, tmp_path / "run")
  rows = {"pretrain_step": [], "representation_update": []}
  for name in rows:
    step = getattr(t.agent.steps, name)

    def recording(states, batch, *args, _step=step, _rows=rows[name], active=None):
      _rows.append(batch.obs.shape[1])  # batch.obs: [seeds, batch, H, W, C]
      return _step(states, batch, *args, active=active)
    setattr(t.agent.steps, name, recording)
  try:
    _run_stages(t, STAGE1)
    pairs = t.agent.runs[0].replay.num_valid_pairs
    assert rows["pretrain_step"] == [24] * (2 * (pairs // 24))
    assert t.agent.host["pretrain_updates"] == 2 * (pairs // 24)
    _run_stages(t, (lfa_agent.STAGE_JOINT,))
    assert rows["representation_update"] and set(rows["representation_update"]) == {64}
  finally:
    _close(t)


def test_pretrain_batch_zero_means_rep_batch():
  c = _tiny()
  assert c.train.pretrain_batch == 0 and config_lib.pretrain_batch(c) == c.train.rep_batch == 64
  c.train.pretrain_batch = 24
  assert config_lib.pretrain_batch(c) == 24
  assert config_lib.pretrain_batch(c.to_dict()) == 24


def test_a_stage1_batch_larger_than_its_data_is_refused_before_anything_runs(tmp_path):
  with pytest.raises(ValueError, match=r"Stage 1's batch \(2000 pairs.*exceeds the 1016 pairs"):
    loop.train(agents.make_agent, _tiny(**{"train.pretrain_batch": 2000}), str(tmp_path / "run"), progress=False)
  assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_replay_smaller_than_stage1s_batch_is_refused_before_anything_runs(tmp_path):
  """The replay keeps only train.replay_capacity of Stage 1's steps, so its capacity bounds the batch too."""
  c = _tiny(**{"train.pretrain_batch": 200, "train.replay_capacity": 160})
  assert config_lib.pretrain_pairs(c) == 160 - c.train.num_envs
  with pytest.raises(ValueError, match=rf"exceeds the {160 - c.train.num_envs} pairs.*replay_capacity=160"):
    loop.train(agents.make_agent, c, str(tmp_path / "run"), progress=False)
  assert not (tmp_path / "run" / "checkpoints").exists()


def _dirs_named(root, name) -> list:
  return [p for p in Path(root).rglob(name) if p.is_dir()]


def test_a_packed_run_has_no_replay_and_resumes_stage_2_refilling_it(finished_run, tmp_path, caplog):
  """bin/pack.py's copy: the latest and best checkpoints without replay; Stage 2 resumes from it with an empty
  replay that the next rollout refills, and the checkpoint records where the stored data was lost."""
  wd = _copy(finished_run, tmp_path)
  steps, latest, best = _steps(wd)
  assert len(steps) > len({latest, best}) and _dirs_named(wd / "checkpoints", "replay")
  out = layout.pack(agents, wd, tmp_path / "packed")
  packed = tmp_path / "packed"
  assert out["runs"] == ["."] and out["dropped_bytes"] > 0
  assert sorted(int(p.name) for p in (packed / "checkpoints").iterdir()) == sorted({latest, best})
  assert not _dirs_named(packed, "replay")
  assert layout.read_metrics(packed) == layout.read_metrics(wd)
  assert out["bytes"] + out["dropped_bytes"] == layout.dir_bytes(wd)
  with pytest.raises(FileExistsError, match="not empty"):
    layout.pack(agents, wd, packed)
  with pytest.raises(ValueError, match="inside"):
    layout.pack(agents, wd, wd / "sub")

  c = _tiny(**{"train.total_steps": 4096})
  with caplog.at_level("WARNING"):
    t = _loop(c, packed)
  try:
    assert t.resumed_from == latest and t.env_steps == 3072
    assert "has no replay" in caplog.text and t.host["replay_dropped"] == [3072]
    assert len(t.agent.runs[0].replay) == 0
  finally:
    _close(t)
  summary = loop.train(agents.make_agent, c, str(packed), progress=False)
  assert summary["env_steps"] == 4096 and summary["stage"] == loop.DONE
  host = _latest_host(packed)
  assert host["replay_dropped"] == [3072]
  refilled = ckpt_lib.Checkpointer(packed, create=False)
  try:
    _, _, replay = refilled.restore(t.state)
  finally:
    refilled.close()
  # The replay holds the two rollouts since the resume, and only them.
  assert replay[f"seed_{c.seed}"]["obs"].shape[:2] == (c.train.num_envs, (4096 - 3072) // c.train.num_envs)
  recs = layout.read_metrics(packed)
  assert [r["step"] for r in recs if "rep/loss" in r][-2:] == [3584, 4096]


def _collected(tmp_path, c) -> tuple[Path, list]:
  """A run stopped after Stage 1's random collection, and its replay."""
  t = _loop(c, tmp_path / "run")
  try:
    _run_stages(t, (lfa_agent.STAGE_COLLECT,))
    assert t.host["stage"] == lfa_agent.STAGE_PRETRAIN
    return tmp_path / "run", t.agent.replay_state()
  finally:
    _close(t)


def test_a_params_only_pack_evaluates_like_the_run_and_refuses_to_train(finished_run, tmp_path):
  """bin/pack.py --params_only: no checkpoints, each seed's final params alone; the final evaluation of every
  seed reads them as it reads the run's latest checkpoint, and gives the same returns."""
  from lfa_jax.run import evaluate
  wd = finished_run
  packed = tmp_path / "final"
  out = layout.pack(agents, wd, packed, params_only=True)
  assert out["runs"] == ["."] and not (packed / "checkpoints").exists()
  assert layout.read_metrics(packed) == layout.read_metrics(wd) and layout.read_seeds(packed) == layout.read_seeds(wd)
  assert out["bytes"] < 0.5 * layout.pack(agents, wd, tmp_path / "resumable")["bytes"]  # no optimiser state
  _, latest, _ = _steps(wd)
  _, want, _ = layout.load_params(agents, wd, 0, latest)
  _, got, source = layout.load_params(agents, packed, 0)
  assert f"checkpoint {latest}" in source
  for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got), strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  a = evaluate.evaluate_all_seeds(agents, wd, episodes=2, out=tmp_path / "run.json")
  b = evaluate.evaluate_all_seeds(agents, packed, episodes=2)
  for key in ("returns", "checkpoint_step", "env_steps", "episode_seeds"):
    assert [r[key] for r in a["results"].values()] == [r[key] for r in b["results"].values()], key
  with pytest.raises(ckpt_lib.CheckpointError, match="leave --step out"):
    layout.load_params(agents, packed, 0, step=latest + 1)
  with pytest.raises(ckpt_lib.CheckpointError, match="params-only copy"):
    _loop(_tiny(), packed)
  record = packed / "seed_0" / layout.PARAMS_RECORD
  record.write_text(record.read_text().replace('"params_sha256": "', '"params_sha256": "0'))
  with pytest.raises(ckpt_lib.CheckpointError, match="corrupt"):
    layout.load_params(agents, packed, 0)


def test_a_params_only_pack_of_an_unfinished_run_is_refused(tmp_path):
  wd = tmp_path / "run"
  assert loop.train(agents.make_agent, _tiny(), str(wd), progress=False, stop_after=lfa_agent.STAGE_COLLECT)["stopped"]
  with pytest.raises(ckpt_lib.CheckpointError, match="is not finished"):
    layout.pack(agents, wd, tmp_path / "final", params_only=True)
  assert not (tmp_path / "final").exists()


def test_seeds_split_from_a_lockstep_run_train_on_as_they_would_alone(tmp_path):
  """bin/split.py: seed 1 cut out of a two-seed run at the end of Stage 1, packed (so its random frames are
  collected again and checked against the split's own replay digest), then trained to the end, ends with the
  params and log of seed 1 trained alone from the start."""
  c = _tiny()
  both = tmp_path / "both"
  assert loop.train(agents.make_agent, c, str(both), seeds=[0, 1], progress=False, stop_after=lfa_agent.STAGE_PRETRAIN)["stopped"]
  record = layout.split(agents, both, tmp_path / "piece", [1])
  assert record["seeds"] == [1] and record["from_seeds"] == [0, 1] and record["stage"] == lfa_agent.STAGE_JOINT
  assert json.loads((tmp_path / "piece" / "config.json").read_text())["seed"] == 1
  assert _latest_host(tmp_path / "piece")["wall_s"] == pytest.approx(_latest_host(both)["wall_s"] / 2)
  layout.pack(agents, tmp_path / "piece", tmp_path / "packed")
  assert loop.train(agents.make_agent, c, str(tmp_path / "packed"), seeds=[1], progress=False)["stage"] == loop.DONE
  assert _latest_host(tmp_path / "packed").get("replay_rebuilt") == [1024]
  assert loop.train(agents.make_agent, c, str(tmp_path / "alone"), seeds=[1], progress=False)["stage"] == loop.DONE
  _, want, _ = layout.load_params(agents, tmp_path / "alone", 0, _steps(tmp_path / "alone")[1])
  _, got, _ = layout.load_params(agents, tmp_path / "packed", 0, _steps(tmp_path / "packed")[1])
  for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got), strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  strip = lambda rs: [{k: v for k, v in r.items() if not (k.endswith("_s") or k.startswith("time/"))} for r in rs]
  assert strip(layout.read_metrics(tmp_path / "packed", 1)) == strip(layout.read_metrics(tmp_path / "alone", 1))
  with pytest.raises(ValueError, match="distinct seeds of"):
    layout.split(agents, both, tmp_path / "bad", [2])
  with pytest.raises(FileExistsError, match="not empty"):
    layout.split(agents, both, tmp_path / "piece", [0])


def test_a_packed_stage1_checkpoint_collects_its_replay_again_and_resumes(tmp_path, caplog):
  """Stage 1 pre-trains on the random frames in its replay: a packed copy has none, so the resume collects them
  again (fresh actors start from the seeds as the run's did) and goes on only if their sha256 is the saved one."""
  c = _tiny()
  wd, replay = _collected(tmp_path, c)
  layout.pack(agents, wd, tmp_path / "packed")
  assert not _dirs_named(tmp_path / "packed", "replay")
  with caplog.at_level("INFO"):
    t = _loop(c, tmp_path / "packed")
  try:
    assert t.host["replay_rebuilt"] == [c.train.pretrain_steps] and "rebuilt it" in caplog.text
    got = t.agent.replay_state()
    for want, have in zip(replay, got):
      assert sorted(want) == sorted(have) == ["actions", "capacity", "is_first", "obs"]
      for k in want:
        np.testing.assert_array_equal(want[k], have[k])
    _run_stages(t, STAGE1)
    assert t.host["stage"] == lfa_agent.STAGE_JOINT and t.agent.host["pretrain_epoch"] == c.train.pretrain_epochs
  finally:
    _close(t)


def test_a_packed_stage1_checkpoint_whose_data_is_not_reproduced_is_refused(tmp_path):
  """An env that does not replay the same frames (here: a saved digest that no longer matches) cannot resume
  Stage 1 from a packed copy; the copy still evaluates."""
  c = _tiny()
  wd, _ = _collected(tmp_path, c)
  layout.pack(agents, wd, tmp_path / "packed")
  step = _steps(tmp_path / "packed")[1]
  meta = tmp_path / "packed" / "checkpoints" / str(step) / ckpt_lib.INTEGRITY_ITEM / "metadata"
  digests = json.loads(meta.read_text())
  meta.write_text(json.dumps(dict(digests, replay="0" * 64)))
  with pytest.raises(ckpt_lib.CheckpointError, match="has no replay.*'pretrain' cannot continue.*did not reproduce"):
    _loop(c, tmp_path / "packed")
  assert export.load_agent(agents, tmp_path / "packed").params is not None


def test_stop_after_pretrain_ends_at_stage1_and_a_packed_copy_finishes_the_run(tmp_path, caplog):
  """stop_after='pretrain' saves at the end of Stage 1 and returns; a packed copy of that workdir (no replay, as
  committed between sessions) resumes on its own: its replay is collected again and matches, Stage 2 runs."""
  c = _tiny()
  with pytest.raises(ValueError, match=r"stop_after 'stage1' is not a stage of lfa; its stages are "
                                       r"\['collect', 'pretrain', 'joint'\]"):
    loop.train(agents.make_agent, c, str(tmp_path / "bad"), progress=False, stop_after="stage1")
  assert not ckpt_lib.has_checkpoint(tmp_path / "bad")
  wd = tmp_path / "run"
  summary = loop.train(agents.make_agent, c, str(wd), progress=False, stop_after=lfa_agent.STAGE_PRETRAIN)
  assert summary["stopped"] and summary["stopped_after"] == "pretrain"
  assert summary["stage"] == lfa_agent.STAGE_JOINT and summary["env_steps"] == c.train.pretrain_steps
  recs = layout.read_metrics(wd)
  assert [r["pretrain/epoch"] for r in recs if "pretrain/epoch" in r] == [1]
  assert not any("ppo/loss" in r for r in recs)
  assert _latest_host(wd)["stage"] == lfa_agent.STAGE_JOINT
  layout.pack(agents, wd, tmp_path / "packed")
  assert not _dirs_named(tmp_path / "packed", "replay")
  with caplog.at_level("INFO"):
    done = loop.train(agents.make_agent, c, str(tmp_path / "packed"), progress=False)
  assert "rebuilt it" in caplog.text
  assert done["stage"] == loop.DONE and done["env_steps"] >= c.train.total_steps
  assert not done["stopped"] and done["stopped_after"] is None
  host = _latest_host(tmp_path / "packed")
  assert host["replay_rebuilt"] == [c.train.pretrain_steps] and "replay_dropped" not in host
  # Each start is on the record: the first at step 0 in Stage 1, the resume at the end of it.
  assert [(s["env_steps"], s["stage"]) for s in done["starts"]] == [(0, "collect"), (c.train.pretrain_steps, "joint")]
  assert all(s["machine"] and s["time"] for s in host["starts"])
  assert all(r["time/load_avg"] >= 0 for r in layout.read_metrics(tmp_path / "packed") if "ppo/loss" in r)
  assert any("ppo/loss" in r for r in layout.read_metrics(tmp_path / "packed"))
  # A run already past the stage named goes on.
  assert not loop.train(agents.make_agent, c, str(wd), progress=False, stop_after=lfa_agent.STAGE_PRETRAIN)["stopped"]


def test_a_run_started_from_another_runs_stage1_checkpoint_trains_its_own_config(tmp_path):
  """bin/train.py --start_from: a Stage 2 variant begins at the end of another run's Stage 1, under its own
  config; it records where it came from and what changed, the source stays as it was, and the same command
  resumes it."""
  c = _tiny()
  t = _loop(c, tmp_path / "src")
  try:
    _run_stages(t, STAGE1)
    assert t.host["stage"] == lfa_agent.STAGE_JOINT
    stage1_params = jax.device_get(t.state.params)
  finally:
    _close(t)
  src, dest = tmp_path / "src", tmp_path / "variant"
  src_steps, src_recs = _steps(src), layout.read_metrics(src)
  variant = _tiny(**{"loss.policy_coef": 3.0})
  seen = {}
  original = loop.Loop._run_stage

  def spy(self, stage, stop, bar):  # the params the variant's Stage 2 starts from
    seen.setdefault("params", jax.device_get(self.state.params))
    return original(self, stage, stop, bar)
  loop.Loop._run_stage = spy
  try:
    summary = loop.train(agents.make_agent, variant, str(dest), progress=False, start_from=str(src))
  finally:
    loop.Loop._run_stage = original
  assert summary["env_steps"] == 3072 and summary["stage"] == loop.DONE
  for a, b in zip(jax.tree_util.tree_leaves(stage1_params), jax.tree_util.tree_leaves(seen["params"])):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  record = json.loads((dest / layout.FORKED_FROM_FILE).read_text())
  assert record["step"] == src_steps[1] and record["env_steps"] == 1024 and record["stage"] == lfa_agent.STAGE_JOINT
  assert record["changes"] == {"loss.policy_coef": {"from": 0.1, "to": 3.0}}
  assert json.loads((dest / "config.json").read_text())["loss"]["policy_coef"] == 3.0
  recs = layout.read_metrics(dest)
  assert recs[:len(src_recs)] == src_recs and any("ppo/loss" in r for r in recs[len(src_recs):])
  assert _steps(src) == src_steps and layout.read_metrics(src) == src_recs
  assert loop.train(agents.make_agent, variant, str(dest), progress=False, start_from=str(src))["env_steps"] == 3072
  with pytest.raises(ckpt_lib.CheckpointError, match="was started from checkpoint"):
    loop.train(agents.make_agent, variant, str(dest), progress=False, start_from=str(src), start_step=src_steps[1] + 1)
  with pytest.raises(ckpt_lib.CheckpointError, match="does not match this config"):
    loop.train(agents.make_agent, _tiny(**{"net.latent_dim": 6}), str(tmp_path / "other"), progress=False, start_from=str(src))
  with pytest.raises(ckpt_lib.CheckpointError, match="no checkpoint at step 99"):
    loop.train(agents.make_agent, variant, str(tmp_path / "third"), progress=False, start_from=str(src), start_step=99)


class _NoBar:
  def update(self, n):
    pass

  def set_postfix_str(self, s):
    pass


def _checkpoint_steps(workdir) -> list[int]:
  c = ckpt_lib.Checkpointer(workdir, create=False)
  try:
    return c.all_steps()
  finally:
    c.close()


def test_a_stop_saves_once_and_not_again_where_the_last_checkpoint_stands(tmp_path, monkeypatch):
  """A stop saves the run where it stands, unless its latest checkpoint is already there (a second copy
  of the same state costs a checkpoint's disk and, for a packed run, its size in the repository)."""

  class StoppedFlag(loop.StopFlag):
    set = True  # as if SIGTERM had come before the first step

    def __init__(self):
      pass

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      return False

  monkeypatch.setattr(loop, "StopFlag", StoppedFlag)
  c = _tiny()
  t = _loop(c, tmp_path)
  summary = t.run()  # nothing saved yet: the stop writes the first checkpoint
  assert summary["stopped"] and t.host["saves"] == 1
  assert _checkpoint_steps(tmp_path) == [1]
  t = _loop(c, tmp_path)  # resumed at that checkpoint, stopped again before any work
  assert t.run()["stopped"] and t.host["saves"] == 1
  assert _checkpoint_steps(tmp_path) == [1]


def test_missing_checkpoint_and_config_errors(tmp_path):
  with pytest.raises(ckpt_lib.CheckpointError, match="config.json"):
    export.load_agent(agents, tmp_path)
  with pytest.raises(FileNotFoundError, match="known configs"):
    load_config_file("no_such_config")


def _wait_for(predicate, timeout, poll=0.5):
  deadline = time.time() + timeout
  while time.time() < deadline:
    if predicate():
      return True
    time.sleep(poll)
  return False


def _kill_when(cmd, env, ready, timeout=300):
  """Starts `cmd`, SIGKILLs it once `ready()` holds."""
  proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  try:
    assert _wait_for(ready, timeout, poll=0.1), "the run made no progress"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()


def _record_id(r) -> tuple:
  """What makes a metrics record unique: its step, its kind (its keys) and its pre-training epoch."""
  return r["step"], tuple(sorted(r)), r.get("pretrain/epoch")


def _latest_host(wd) -> dict:
  """The host counters of the newest checkpoint: the loop's, with the agent's under "agent"."""
  steps = [int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()]
  return json.loads((wd / "checkpoints" / str(max(steps)) / "host" / "metadata").read_text())


@pytest.mark.slow
def test_kill_9_then_resume(tmp_path):
  """A run killed with SIGKILL in Stage 1's pre-training, then again in Stage 2, resumes from its last finished
  checkpoint each time (mid-epoch in Stage 1) and ends with no record of any kind duplicated or lost."""
  wd = tmp_path / "run"
  epochs = 12
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", f"{ROOT / 'configs' / 'experiment.py'}:smoke",
         "--workdir", str(wd), "--noprogress", "--config.train.total_steps=4096",
         "--config.train.pretrain_steps=1024", f"--config.train.pretrain_epochs={epochs}", "--config.eval.every=2048",
         "--config.eval.episodes=2", "--config.log.checkpoint_every=512", "--config.train.rep_every=256",
         "--config.log.pretrain_checkpoint_every=8"]
  env = dict(os.environ, PYTHONUNBUFFERED="1")

  def mid_pretraining():
    recs = layout.read_metrics(wd)
    return any("pretrain/epoch" in r and r["pretrain/epoch"] >= 2 for r in recs)
  _kill_when(cmd, env, mid_pretraining)
  host = _latest_host(wd)
  assert host["stage"] == lfa_agent.STAGE_PRETRAIN and host["agent"]["shared"]["pretrain_updates"] > 0, \
      "not killed during pre-training"
  assert not any("ppo/loss" in r for r in layout.read_metrics(wd))

  def joint_checkpoint():
    return any("ppo/loss" in r and r["step"] >= 2560 for r in layout.read_metrics(wd))
  _kill_when(cmd, env, joint_checkpoint)
  assert max(r["step"] for r in layout.read_metrics(wd)) < 4096
  done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-2000:]
  recs = layout.read_metrics(wd)
  ids = [_record_id(r) for r in recs]
  dupes = sorted({i for i in ids if ids.count(i) > 1})
  assert not dupes, f"records duplicated by the resumes: {dupes[:5]}"
  assert [r["pretrain/epoch"] for r in recs if "pretrain/epoch" in r] == list(range(1, epochs + 1))
  ppo_steps = [r["step"] for r in recs if "ppo/loss" in r]
  assert ppo_steps == list(range(1024 + 512, 4097, 512))
  assert [r["step"] for r in recs if "eval/return_mean" in r] == [2048, 4096]
  assert [r["step"] for r in recs] == sorted(r["step"] for r in recs)
  assert "'env_steps': 4096" in done.stdout


@pytest.mark.slow
def test_sigterm_saves_and_exits_cleanly(tmp_path):
  wd = tmp_path / "run"
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", f"{ROOT / 'configs' / 'experiment.py'}:smoke",
         "--workdir", str(wd), "--noprogress", "--config.train.pretrain_steps=1024",
         "--config.train.pretrain_epochs=1", "--config.log.checkpoint_every=100000"]
  proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
  try:
    assert _wait_for(lambda: any("ppo/loss" in r for r in layout.read_metrics(wd)), 300)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 128 + signal.SIGTERM  # 143, as shells report a SIGTERM (docs/faults.md)
  assert "'stopped': True" in out
  last = max(r["step"] for r in layout.read_metrics(wd))
  ckpt = ckpt_lib.Checkpointer(wd, create=False)
  try:
    _, host, _ = ckpt.restore(_fresh_state(wd), with_replay=False)
  finally:
    ckpt.close()
  assert host["env_steps"] == last


def _fresh_state(wd):
  """A fresh train state of the workdir's seeds, stacked on the seed axis as its checkpoints are."""
  config = ckpt_lib.load_config(wd)
  return seeds_lib.stack([lfa_agent.build_state(seeds_lib.seed_config(config, s)) for s in layout.read_seeds(wd)])


@pytest.mark.parametrize("field, value, message", [
    ("eval.every", 0, r"eval.every must be an integer >= 1"),
    ("train.rep_every", 0, r"train.rep_every must be an integer >= 1"),
    ("train.pretrain_batch", -1, r"train.pretrain_batch must be an integer >= 0"),
    ("train.total_steps", 512, r"train.total_steps \(512\) must be > train.pretrain_steps \(1024\)"),
    ("train.total_steps", 1024, r"train.total_steps \(1024\) must be > train.pretrain_steps"),
    ("train.num_envs", 0, r"train.num_envs must be an integer >= 1"),
    ("eval.episodes", -1, r"eval.episodes must be an integer >= 1"),
    ("log.checkpoint_every", 0, r"log.checkpoint_every must be an integer >= 1"),
    ("log.keep", 0, r"log.keep must be an integer >= 1"),
    ("loss.gamma", 1.5, r"loss.gamma must be a number >= 0 and <= 1"),
    ("optim.lr", 0.0, r"optim.lr must be a number > 0"),
    ("env.image_size", 36, r"env.image_size must be divisible by 2 \*\* len\(net.channels\) = 8"),
])
def test_validate_names_the_field_and_its_range_before_anything_runs(tmp_path, field, value, message):
  with pytest.raises(ValueError, match=message):
    loop.train(agents.make_agent, _tiny(**{field: value}), str(tmp_path / "run"), progress=False)
  assert not (tmp_path / "run").exists()


def _train_cli(wd, *overrides):
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", f"{ROOT / 'configs' / 'experiment.py'}:smoke",
         "--workdir", str(wd), "--noprogress", *overrides]
  return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_train_cli_refuses_mistakes_in_one_line_with_exit_2(tmp_path):
  wd = tmp_path / "run"
  line = _error_line(_train_cli(wd, "--config.train.nonexistent=1"))
  assert "unknown config key 'nonexistent' in --config.train.nonexistent" in line
  assert "eval.every must be an integer >= 1" in _error_line(_train_cli(wd, "--config.eval.every=0"))
  assert "unknown environment" in _error_line(_train_cli(wd, "--config.env_name=no_such_env"))
  assert not wd.exists()


def test_an_old_layout_or_an_old_config_is_refused_in_one_line(tmp_path):
  """A single run of the layout before `lfa_jax.run.layout` (metrics.jsonl and a checkpoint at the top, no
  seeds.json), and a run whose config.json lacks a key of today's config (written before net.input_norm
  existed) or has one it does not know: evaluation refuses each in one line naming what is wrong, and training
  does not resume the old config, writing nothing."""
  c = _tiny()
  old = tmp_path / "old"
  ckpt_lib.write_config(old, c)
  ckpt = ckpt_lib.Checkpointer(old)
  ckpt.save(1, lfa_agent.build_state(c), {"env_steps": 3072, "stage": lfa_agent.STAGE_JOINT}, eval_return=10.0)
  ckpt.close()
  (old / metrics.METRICS_FILE).write_text(json.dumps({"step": 3072, "eval/return_mean": 10.0}) + "\n")
  with pytest.raises(ckpt_lib.CheckpointError, match=r"is neither a training workdir \(no seeds.json\)"):
    layout.Workdir.open(old)
  line = _error_line(_evaluate_one_episode(old))
  assert f"{old} is neither a training workdir" in line

  wd = tmp_path / "run"
  loop.train(agents.make_agent, c, str(wd), progress=False)
  saved = json.loads((wd / "config.json").read_text())
  del saved["net"]["input_norm"]
  (wd / "config.json").write_text(json.dumps(saved))
  files = lambda: sorted((str(p.relative_to(wd)), p.stat().st_mtime_ns) for p in wd.rglob("*"))
  before = files()
  for reader in (layout.Workdir.open, lambda w: export.load_agent(agents, w)):
    with pytest.raises(ConfigKeyError, match=rf"{wd / 'config.json'} is not a config of this version \(it lacks "
                                             rf"net.input_norm\): write every key"):
      reader(wd)
  line = _error_line(_evaluate_one_episode(wd))
  assert "it lacks net.input_norm" in line and "default_config()" in line
  with pytest.raises(ConfigKeyError, match="it lacks net.input_norm"):
    loop.train(agents.make_agent, c, str(wd), progress=False)
  assert files() == before
  saved["net"]["input_norm"], saved["net"]["old_field"] = "frame", 1
  (wd / "config.json").write_text(json.dumps(saved))
  assert "it has unknown key(s) net.old_field" in _error_line(_evaluate_one_episode(wd))


def _evaluate_one_episode(wd):
  cmd = [sys.executable, str(ROOT / "bin" / "evaluate.py"), "--workdir", str(wd), "--episodes", "1"]
  return subprocess.run(cmd, capture_output=True, text=True, timeout=300)
