"""Tests for lfa_jax.data.replay: pairs never straddle an episode end."""

import chex
import numpy as np
import pytest

from lfa_jax.data.replay import ReplayBuffer


def make_streams(rng, num_envs, steps, max_len, obs_shape=(3, 3, 1)):
  """Scripted streams whose frames encode (env, episode, t).

  Returns obs u8[T, N, *obs_shape] with pixel 0 = env, 1 = episode, 2 = t within
  episode; actions int32[T, N] = 1000 * episode + t; is_first bool[T, N].
  """
  obs = np.zeros((steps, num_envs, *obs_shape), np.uint8)
  actions = np.zeros((steps, num_envs), np.int32)
  is_first = np.zeros((steps, num_envs), bool)
  for n in range(num_envs):
    episode, t, length = 0, 0, rng.integers(1, max_len + 1)
    for s in range(steps):
      if t == length:
        episode, t, length = episode + 1, 0, rng.integers(1, max_len + 1)
      flat = obs[s, n].reshape(-1)
      flat[:3] = (n, episode, t)
      actions[s, n] = 1000 * episode + t
      is_first[s, n] = t == 0
      t += 1
  return obs, actions, is_first


def decode(obs):
  flat = obs.reshape(obs.shape[0], -1)
  return flat[:, 0].astype(int), flat[:, 1].astype(int), flat[:, 2].astype(int)


def assert_successors(obs_t, action_t, obs_tp1):
  env0, ep0, t0 = decode(obs_t)
  env1, ep1, t1 = decode(obs_tp1)
  np.testing.assert_array_equal(env0, env1)
  np.testing.assert_array_equal(ep0, ep1)
  np.testing.assert_array_equal(t0 + 1, t1)
  np.testing.assert_array_equal(action_t, 1000 * ep0 + t0)


def all_valid_pairs(obs, is_first, keep):
  """Brute force: the (env, episode, t) of every within-episode pair in the last `keep` steps."""
  pairs = set()
  steps, num_envs = is_first.shape
  for n in range(num_envs):
    for s in range(max(0, steps - keep), steps - 1):
      if not is_first[s + 1, n]:
        pairs.add(tuple(obs[s, n].reshape(-1)[:3]))
  return pairs


def test_never_straddles_and_shapes():
  rng = np.random.default_rng(0)
  obs, actions, is_first = make_streams(rng, num_envs=4, steps=200, max_len=7)
  buf = ReplayBuffer(capacity=4 * 64)
  for start in range(0, 200, 25):  # whole rollouts of 25 steps
    buf.add(obs[start:start + 25], actions[start:start + 25], is_first[start:start + 25])
  o, a, o1 = buf.sample(np.random.default_rng(1), 512)
  chex.assert_shape([o, o1], (512, 3, 3, 1))
  chex.assert_shape(a, (512,))
  assert o.dtype == np.uint8 and a.dtype == np.int32
  assert_successors(o, a, o1)


def test_ring_wraparound_keeps_newest_and_pairs_across_the_seam():
  rng = np.random.default_rng(2)
  steps, slots = 53, 10
  obs, actions, is_first = make_streams(rng, num_envs=2, steps=steps, max_len=6)
  buf = ReplayBuffer(capacity=2 * slots)
  for s in range(steps):  # one step at a time, T=1
    buf.add(obs[s:s + 1], actions[s:s + 1], is_first[s:s + 1])
  assert len(buf) == 2 * slots
  state = buf.state_dict()
  np.testing.assert_array_equal(state["obs"], obs[-slots:].swapaxes(0, 1))
  expected = all_valid_pairs(obs, is_first, keep=slots)
  assert buf.num_valid_pairs == len(expected)
  seen = set()
  for o, a, o1 in buf.iterate_epoch(np.random.default_rng(3), 4, drop_last=False):
    assert_successors(o, a, o1)
    seen.update(tuple(x.reshape(-1)[:3]) for x in o)
  assert seen == expected


def test_whole_rollout_equals_per_step_adds_and_wrap_in_one_add():
  rng = np.random.default_rng(4)
  obs, actions, is_first = make_streams(rng, num_envs=3, steps=40, max_len=5)
  a, b = ReplayBuffer(capacity=3 * 16), ReplayBuffer(capacity=3 * 16)
  a.add(obs[:7], actions[:7], is_first[:7])
  a.add(obs[7:], actions[7:], is_first[7:])  # 33 steps > 16 slots: keeps the newest
  for s in range(40):
    b.add(obs[s:s + 1], actions[s:s + 1], is_first[s:s + 1])
  for key in ("obs", "actions", "is_first"):
    np.testing.assert_array_equal(a.state_dict()[key], b.state_dict()[key])
  assert a.num_valid_pairs == b.num_valid_pairs == len(all_valid_pairs(obs, is_first, 16))


def test_sampling_covers_valid_pairs_uniformly():
  rng = np.random.default_rng(5)
  obs, actions, is_first = make_streams(rng, num_envs=2, steps=30, max_len=4)
  buf = ReplayBuffer(capacity=60)
  buf.add(obs, actions, is_first)
  expected = all_valid_pairs(obs, is_first, keep=30)
  o, _, _ = buf.sample(np.random.default_rng(6), 20_000)
  keys, counts = np.unique(o.reshape(len(o), -1)[:, :3], axis=0, return_counts=True)
  assert {tuple(k) for k in keys} == expected
  mean = 20_000 / len(expected)
  assert np.all(np.abs(counts - mean) < 5 * np.sqrt(mean))  # about uniform


def test_iterate_epoch_full_batches_visit_each_pair_once():
  rng = np.random.default_rng(7)
  obs, actions, is_first = make_streams(rng, num_envs=4, steps=50, max_len=9)
  buf = ReplayBuffer(capacity=400)
  buf.add(obs, actions, is_first)
  batches = list(buf.iterate_epoch(np.random.default_rng(8), 16))
  assert len(batches) == buf.num_valid_pairs // 16
  flat = np.concatenate([o.reshape(16, -1)[:, :3] for o, _, _ in batches])
  assert len({tuple(x) for x in flat}) == len(flat)  # no pair twice
  for o, a, o1 in batches:
    chex.assert_shape(o, (16, 3, 3, 1))
    assert_successors(o, a, o1)


def test_state_dict_round_trip_and_continuation():
  rng = np.random.default_rng(9)
  obs, actions, is_first = make_streams(rng, num_envs=2, steps=30, max_len=5)
  buf = ReplayBuffer(capacity=24)
  buf.add(obs[:20], actions[:20], is_first[:20])
  copy = ReplayBuffer(capacity=24)
  copy.load_state_dict(buf.state_dict())
  buf.add(obs[20:], actions[20:], is_first[20:])
  copy.add(obs[20:], actions[20:], is_first[20:])
  assert copy.num_valid_pairs == buf.num_valid_pairs
  for x, y in zip(buf.sample(np.random.default_rng(10), 64), copy.sample(np.random.default_rng(10), 64)):
    np.testing.assert_array_equal(x, y)


def test_continuous_actions_and_memory_figure():
  buf = ReplayBuffer(100_000, num_streams=8, obs_shape=(96, 96, 1), action_shape=(3,),
                     action_dtype=np.float32)
  assert buf.nbytes == pytest.approx(0.92e9, rel=0.02)
  assert buf._actions.dtype == np.float32
  with pytest.raises(TypeError, match="floating"):
    buf.add(np.zeros((1, 8, 96, 96, 1), np.uint8), np.zeros((1, 8, 3), np.int32), np.zeros((1, 8), bool))


def test_clear_errors():
  buf = ReplayBuffer(capacity=10)
  with pytest.raises(ValueError, match="no valid pairs"):
    buf.sample(np.random.default_rng(0), 4)
  with pytest.raises(TypeError, match="uint8"):
    buf.add(np.zeros((2, 2, 3), np.float32), np.zeros((2, 2)), np.zeros((2, 2), bool))
  with pytest.raises(ValueError, match="is_first"):
    buf.add(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.int32), np.zeros((2, 3), bool))
  buf.add(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.int32), np.zeros((2, 2), bool))
  with pytest.raises(ValueError, match="streams"):
    buf.add(np.zeros((2, 3, 3), np.uint8), np.zeros((2, 3), np.int32), np.zeros((2, 3), bool))
  with pytest.raises(ValueError, match="obs shape"):
    buf.add(np.zeros((2, 2, 4), np.uint8), np.zeros((2, 2), np.int32), np.zeros((2, 2), bool))
  with pytest.raises(ValueError, match="at least 2"):
    ReplayBuffer(capacity=5).add(np.zeros((1, 3, 1), np.uint8), np.zeros((1, 3), np.int32),
                                 np.zeros((1, 3), bool))
