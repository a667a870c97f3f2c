"""End to end: the smoke config learns the toy task; runs resume after kill -9; bad workdirs are refused."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import export, metrics, toy, trainer
from lfa_jax.config import load_config_file

ROOT = Path(__file__).resolve().parents[1]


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
  return [r["train/episode_return"] for r in metrics.read_metrics(workdir) if "train/episode_return" in r]


@pytest.mark.slow
@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_smoke_config_learns_the_toy_task(tmp_path, compute_dtype):
  """Joint LFA must beat random (16 of 31.5) by a wide margin on a task a single frame cannot solve.

  bfloat16 is what the cpu configs compute in: it must not cost the learning.
  """
  c = load_config_file("smoke")
  c.net.compute_dtype = compute_dtype
  summary = trainer.train(c, str(tmp_path / "joint"), progress=False)
  late = np.mean(_train_returns(tmp_path / "joint")[-12:])
  random_return = toy.random_return()
  print(f"joint: best eval {summary['best_eval']:.2f}, last eval {summary['last_eval']:.2f}, "
        f"late train return {late:.2f}, random {random_return}")
  assert summary["env_steps"] == c.train.total_steps
  assert summary["best_eval"] > random_return + 5.0
  assert late > random_return + 4.0


def test_run_writes_logs_checkpoints_and_refuses_another_config(tmp_path):
  wd = tmp_path / "run"
  c = _tiny()
  summary = trainer.train(c, str(wd), progress=False)
  assert summary["env_steps"] == 3072 and summary["stage"] == "joint"
  saved = json.loads((wd / "config.json").read_text())
  assert saved["env_name"] == "toy" and saved["train"]["total_steps"] == 3072
  recs = metrics.read_metrics(wd)
  assert any("eval/return_mean" in r for r in recs)
  assert any("pretrain/epoch" in r for r in recs)
  assert any("ppo/loss" in r and "rep/loss" in r for r in recs)
  assert ckpt_lib.Checkpointer(wd, create=False).latest_step() is not None
  # Evaluation needs only the workdir, and so do the exported params.
  agent = export.load_agent(wd)
  result = agent.evaluate([5, 6])
  assert len(result["returns"]) == 2 and 0 <= result["mean"] <= 32
  out = export.export_params(wd, tmp_path / "exported")
  again = export.load_agent(out).evaluate([5, 6])
  assert again["returns"] == result["returns"]
  # The same workdir with another config is refused before anything is touched.
  before = sorted(p.name for p in (wd / "checkpoints").iterdir())
  other = _tiny(**{"loss.beta": 1.0})
  with pytest.raises(ckpt_lib.CheckpointError, match="loss.beta"):
    trainer.train(other, str(wd), progress=False)
  assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == before


def test_corrupt_checkpoint_is_refused(tmp_path):
  wd = tmp_path / "run"
  c = _tiny(**{"train.total_steps": 1024})  # Stage 1 only
  trainer.train(c, str(wd), progress=False)
  ckpt = ckpt_lib.Checkpointer(wd, create=False)
  step = ckpt.latest_step()
  ckpt.close()
  # Truncate every array file of the train state.
  state_dir = wd / "checkpoints" / str(step) / "state"
  files = [p for p in state_dir.rglob("*") if p.is_file() and p.stat().st_size > 0]
  assert files
  for p in files:
    p.write_bytes(b"\0" * 7)
  with pytest.raises(ckpt_lib.CheckpointError, match="corrupt"):
    trainer.train(c, str(wd), progress=False)
  with pytest.raises(ckpt_lib.CheckpointError, match="corrupt"):
    export.load_agent(wd)


def test_missing_checkpoint_and_config_errors(tmp_path):
  with pytest.raises(ckpt_lib.CheckpointError, match="config.json"):
    export.load_agent(tmp_path)
  with pytest.raises(FileNotFoundError, match="known configs"):
    load_config_file("no_such_config")


def _wait_for(predicate, timeout):
  deadline = time.time() + timeout
  while time.time() < deadline:
    if predicate():
      return True
    time.sleep(0.5)
  return False


@pytest.mark.slow
def test_kill_9_then_resume(tmp_path):
  """A run killed with SIGKILL mid-way resumes from its last finished checkpoint and ends with unique log steps."""
  wd = tmp_path / "run"
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", str(ROOT / "configs" / "smoke.py"),
         "--workdir", str(wd), "--noprogress", "--config.train.total_steps=4096",
         "--config.train.pretrain_steps=1024", "--config.train.pretrain_epochs=1", "--config.eval.every=4096",
         "--config.eval.episodes=2", "--config.log.checkpoint_every=512", "--config.train.rep_every=256"]
  env = dict(os.environ, PYTHONUNBUFFERED="1")
  proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  try:
    def joint_checkpoint():
      recs = metrics.read_metrics(wd)
      return any("ppo/loss" in r and r["step"] >= 2048 for r in recs)
    assert _wait_for(joint_checkpoint, 300), "the run made no progress"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()
  killed_at = max(r["step"] for r in metrics.read_metrics(wd))
  assert killed_at < 4096
  done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-2000:]
  recs = metrics.read_metrics(wd)
  ppo_steps = [r["step"] for r in recs if "ppo/loss" in r]
  assert ppo_steps == sorted(set(ppo_steps)), "metrics were duplicated by the resume"
  assert ppo_steps[-1] == 4096
  assert "'env_steps': 4096" in done.stdout


@pytest.mark.slow
def test_sigterm_saves_and_exits_cleanly(tmp_path):
  wd = tmp_path / "run"
  cmd = [sys.executable, str(ROOT / "bin" / "train.py"), "--config", str(ROOT / "configs" / "smoke.py"),
         "--workdir", str(wd), "--noprogress", "--config.train.pretrain_steps=1024",
         "--config.train.pretrain_epochs=1", "--config.log.checkpoint_every=100000"]
  proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
  try:
    assert _wait_for(lambda: any("ppo/loss" in r for r in metrics.read_metrics(wd)), 300)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 0
  assert "'stopped': True" in out
  last = max(r["step"] for r in metrics.read_metrics(wd))
  ckpt = ckpt_lib.Checkpointer(wd, create=False)
  _, host, _ = ckpt.restore(_fresh_state(wd), with_replay=False)
  assert host["env_steps"] == last


def _fresh_state(wd):
  config = ckpt_lib.load_config(wd)
  env = trainer.make_env_fn(config)(0)
  state = trainer.build(config, env.action_space)
  env.close()
  return state
