"""The checkpointer keeps the best checkpoint by eval return across restarts, not only within one process."""

import numpy as np

from lfa_jax import checkpoint as ckpt_lib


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
