"""The checkpointer keeps the best checkpoint across restarts; garbled checkpoints are refused by step, and
resuming falls back to the newest intact one."""

import shutil

import numpy as np
import pytest

from lfa_jax.run import checkpoint as ckpt_lib


def _save(ckpt, step, eval_return):
  state = {"w": np.full((3,), float(step), np.float32)}
  ckpt.save(step, state, {"env_steps": step}, eval_return=eval_return)


def test_best_checkpoint_survives_a_restart_and_is_what_best_step_returns(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path, keep=2)
  for step, ret in [(1, 10.0), (2, 50.0), (3, 20.0)]:
    _save(ckpt, step, ret)
  assert ckpt.best_step() == 2
  ckpt.close()

  ckpt = ckpt_lib.Checkpointer(tmp_path, keep=2, create=False)  # a resumed run
  assert ckpt.best_step() == 2
  for step, ret in [(4, 30.0), (5, None), (6, 40.0)]:
    _save(ckpt, step, ret)
  assert ckpt.latest_step() == 6
  assert ckpt.best_step() == 2
  assert ckpt.all_steps() == [2, 5, 6]  # the best, then the last two
  state, host, _ = ckpt.restore({"w": np.zeros((3,), np.float32)}, step=ckpt.best_step(), with_replay=False)
  np.testing.assert_array_equal(state["w"], np.full((3,), 2.0, np.float32))
  assert host["env_steps"] == 2
  ckpt.close()

  ckpt = ckpt_lib.Checkpointer(tmp_path, keep=2, create=False)
  _save(ckpt, 7, 99.0)
  assert ckpt.best_step() == 7
  assert 2 not in ckpt.all_steps()  # no longer the best, and not among the latest two
  ckpt.close()


# ----------------------------------------------------------------------------- integrity


def _state(seed=0):
  rng = np.random.default_rng(seed)
  return {"w": rng.normal(size=(256, 256)).astype(np.float32), "b": np.zeros((3,), np.float32)}


def garble(step_dir, item="state", nbytes=256, mask=0x01):
  """XORs `nbytes` bytes in the middle of the largest file of a checkpoint item; returns that file."""
  files = sorted((p for p in (step_dir / item).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
  path = files[-1]
  data = bytearray(path.read_bytes())
  mid = len(data) // 2
  for i in range(mid, mid + nbytes):
    data[i] ^= mask
  path.write_bytes(bytes(data))
  return path


def test_a_partially_garbled_state_file_is_refused_naming_the_step(tmp_path, monkeypatch):
  ckpt = ckpt_lib.Checkpointer(tmp_path)
  for step in (1, 2):
    ckpt.save(step, _state(), {"env_steps": step}, replay={"obs": np.arange(4096, dtype=np.uint8)})
  garble(tmp_path / "checkpoints" / "2")
  with pytest.raises(ckpt_lib.CheckpointError, match=r"checkpoint 2 .*corrupt.*sha256 of its state"):
    ckpt.restore(_state(), 2)
  state, host, replay = ckpt.restore(_state(), 1)  # the others are untouched
  np.testing.assert_array_equal(state["w"], _state()["w"])
  # orbax itself reads this garbling without complaint: without the checks it loads altered values.
  shutil.rmtree(tmp_path / "checkpoints" / "2" / ckpt_lib.INTEGRITY_ITEM)
  monkeypatch.setattr(ckpt_lib, "nonfinite_leaves", lambda tree: [])
  state, _, _ = ckpt.restore(_state(), 2)
  assert np.sum(state["w"] != _state()["w"]) > 0
  ckpt.close()


def test_a_garbled_replay_or_host_is_refused(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path)
  ckpt.save(1, _state(), {"env_steps": 1}, replay={"obs": np.random.default_rng(1).integers(0, 255, 65536, np.uint8)})
  garble(tmp_path / "checkpoints" / "1", "replay")
  with pytest.raises(ckpt_lib.CheckpointError, match="checkpoint 1"):
    ckpt.restore(_state(), 1)
  ckpt.restore(_state(), 1, with_replay=False)  # evaluation does not read the replay
  ckpt.save(2, _state(), {"env_steps": 2})
  host_file = tmp_path / "checkpoints" / "2" / "host" / "metadata"
  host_file.write_text(host_file.read_text().replace('"env_steps": 2', '"env_steps": 3'))
  with pytest.raises(ckpt_lib.CheckpointError, match="sha256 of its host"):
    ckpt.restore(_state(), 2)
  ckpt.close()


def test_resuming_falls_back_to_the_newest_intact_checkpoint_and_says_which_it_skipped(tmp_path, caplog):
  ckpt = ckpt_lib.Checkpointer(tmp_path, keep=5)
  for step in (1, 2, 3):
    ckpt.save(step, _state(step), {"env_steps": step})
  garble(tmp_path / "checkpoints" / "3")
  (tmp_path / "checkpoints" / "2" / "state" / "manifest.ocdbt").write_bytes(b"\0" * 7)
  with caplog.at_level("WARNING"):
    step, state, host, _ = ckpt.restore_intact(_state())
  assert step == 1 and host["env_steps"] == 1
  np.testing.assert_array_equal(state["w"], _state(1)["w"])
  assert "skipping checkpoint 3" in caplog.text and "skipping checkpoint 2" in caplog.text
  assert ckpt.all_steps() == [1]  # the corrupt ones moved aside, so the next saves can take their numbers
  assert sorted(p.name.split("-")[0] for p in (tmp_path / ckpt_lib.QUARANTINE_DIR).iterdir()) == ["2", "3"]
  ckpt.save(2, _state(9), {"env_steps": 9})
  assert ckpt.restore(_state(), 2)[1]["env_steps"] == 9
  ckpt.close()


def test_no_intact_checkpoint_is_an_error_and_moves_nothing(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path)
  ckpt.save(1, _state(), {"env_steps": 1})
  garble(tmp_path / "checkpoints" / "1")
  with pytest.raises(ckpt_lib.CheckpointError, match="no intact checkpoint.*checkpoint 1"):
    ckpt.restore_intact(_state())
  assert ckpt.all_steps() == [1]
  ckpt.close()


def test_checkpoints_without_a_checksum_still_load_but_not_with_nonfinite_params(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path)
  ckpt.save(1, _state(), {"env_steps": 1})
  bad = _state()
  bad["w"][3, 4] = np.nan
  ckpt.save(2, bad, {"env_steps": 2})
  for step in (1, 2):  # as written before the checksums existed
    shutil.rmtree(tmp_path / "checkpoints" / str(step) / ckpt_lib.INTEGRITY_ITEM)
  assert ckpt.restore(_state(), 1)[1]["env_steps"] == 1
  with pytest.raises(ckpt_lib.CheckpointError, match=r"checkpoint 2 .*non-finite values in \['w'\]"):
    ckpt.restore(_state(), 2)
  ckpt.close()


def test_a_corrupt_metrics_file_is_an_error_naming_the_step(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path)
  _save(ckpt, 1, 5.0)
  _save(ckpt, 2, 6.0)
  ckpt.close()
  (tmp_path / "checkpoints" / "2" / "metrics" / "metrics").write_text('{"eval_ret')
  with pytest.raises(ckpt_lib.CheckpointError, match=r"checkpoint 2 has a corrupt metrics file"):
    ckpt_lib.Checkpointer(tmp_path, create=False)


# ----------------------------------------------------------------------------- workdir checks


def test_a_workdir_without_a_checkpoint_is_fresh_and_one_with_checkpoints_checks_its_config(tmp_path):
  from lfa_jax.config import default_config
  a, b = default_config(), default_config()
  b.loss.beta = 2.0
  ckpt_lib.write_config(tmp_path, a)
  ckpt_lib.check_config(tmp_path, b)  # left by a start that failed before its first checkpoint: no binding
  ckpt_lib.write_config(tmp_path, b)
  (tmp_path / "checkpoints" / "3").mkdir(parents=True)
  (tmp_path / "checkpoints" / "4.orbax-checkpoint-tmp-1").mkdir()
  ckpt_lib.check_config(tmp_path, b)
  with pytest.raises(ckpt_lib.CheckpointError, match="loss.beta"):
    ckpt_lib.check_config(tmp_path, a)


def test_check_writable_reports_a_folder_that_cannot_be_written(tmp_path):
  ckpt_lib.check_writable(tmp_path / "new" / "checkpoints")  # creates it
  assert (tmp_path / "new" / "checkpoints").is_dir() and not list((tmp_path / "new" / "checkpoints").iterdir())
  blocked = tmp_path / "file"
  blocked.write_text("not a folder")
  with pytest.raises(ckpt_lib.CheckpointError, match="is not writable"):
    ckpt_lib.check_writable(blocked / "checkpoints")


def test_restore_host_reads_a_checkpoints_host_record_without_its_arrays(tmp_path):
  ckpt = ckpt_lib.Checkpointer(tmp_path, keep=3)
  for step in (1, 2):
    _save(ckpt, step, None)
  assert ckpt.restore_host(1)["env_steps"] == 1
  assert ckpt.restore_host(2)["env_steps"] == 2
  with pytest.raises(ckpt_lib.CheckpointError, match="no checkpoint at step 7"):
    ckpt.restore_host(7)
  ckpt.close()
