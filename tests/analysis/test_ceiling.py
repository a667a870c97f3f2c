"""The predictor-ceiling probe: fresh predictors on frozen latents, one frame against two."""

import chex
import numpy as np
import pytest

from lfa_jax.analysis import ceiling


def _constant_velocity(episodes: int, length: int, dim: int = 4, seed: int = 0) -> ceiling.Latents:
  """Each latent dimension turns at a constant speed around a circle, in a direction hidden from one frame.

  z_t = (cos(s w t + phi), sin(s w t + phi)) per pair of dimensions, with s = +-1 and the phases
  phi drawn per episode; the action a_t adds an offset B a_t to its own frame only, so it tells
  nothing of the next. From (z_t, a_t) the best forecast cannot tell the direction s; z_{t-1}
  with a_{t-1} reveals it.
  """
  b = np.random.default_rng(123).normal(size=(2, dim)).astype(np.float32) * 0.1  # the same for every seed
  rng = np.random.default_rng(seed)
  w = 0.5
  mu, actions, succ = [], [], []
  for _ in range(episodes):
    s = rng.choice([-1.0, 1.0])
    phi = rng.uniform(0, 2 * np.pi, dim // 2)
    for t in range(length):
      a = rng.integers(0, 2)
      angle = s * w * t + phi
      mu.append(np.concatenate([np.cos(angle), np.sin(angle)]).astype(np.float32) + b[a])
      actions.append(np.eye(2, dtype=np.float32)[a])
      succ.append(t < length - 1)
  return ceiling.Latents(np.stack(mu), np.stack(actions), np.asarray(succ))


def test_examples_hold_the_previous_frame_within_episodes_only():
  lat = _constant_velocity(episodes=3, length=5)
  x, cur, nxt = ceiling.examples(lat, history=False)
  chex.assert_shape([x, cur, nxt], [(12, 6), (12, 4), (12, 4)])
  xh, curh, nxth = ceiling.examples(lat, history=True)
  chex.assert_shape([xh, curh, nxth], [(9, 12), (9, 4), (9, 4)])  # each episode loses its first step
  np.testing.assert_array_equal(xh[0, :4], lat.mu[0])
  np.testing.assert_array_equal(xh[0, 4:6], lat.actions[0])
  np.testing.assert_array_equal(xh[0, 6:10], lat.mu[1])
  np.testing.assert_array_equal(nxth[0], lat.mu[2])
  # no example crosses an episode boundary: the third example starts the second episode's pairs
  np.testing.assert_array_equal(xh[3, :4], lat.mu[5])


def test_two_frames_read_the_velocity_that_one_frame_cannot():
  train = _constant_velocity(episodes=300, length=12, seed=1)
  held = _constant_velocity(episodes=50, length=12, seed=2)
  one = ceiling.fit(train, held, history=False, steps=1500, hidden=64)
  two = ceiling.fit(train, held, history=True, steps=1500, hidden=64)
  assert two["held_vs_copy"] < 0.15, two
  assert one["held_vs_copy"] > 0.5, one
  assert one["held_vs_copy"] > 4 * two["held_vs_copy"]
  assert one["step"] % 100 == 0 or one["step"] == 1500


def test_latents_reject_mismatched_shapes():
  with pytest.raises(ValueError, match="mu \\[N, D\\]"):
    ceiling.Latents(np.zeros((5, 3)), np.zeros((4, 2)), np.zeros(5, bool))
