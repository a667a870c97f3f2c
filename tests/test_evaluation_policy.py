"""Evaluation acts greedily or samples the policy: both reproducible, and they differ."""

import jax
import numpy as np

from conftest import small_config
from lfa_jax import envs
from lfa_jax.agents import learner as learner_lib
from lfa_jax.nets import networks as nets
from lfa_jax.run import evaluation


def _env_fn(seed):
  return envs.make_env("toy", seed=seed, image_size=32, frame_skip=0)


def test_sampled_evaluation_is_reproducible_and_differs_from_the_greedy_one():
  params = nets.init(jax.random.PRNGKey(0), (32, 32, 1), nets.ActionSpec("discrete", 2), small_config())
  seeds = list(range(100, 108))
  greedy = evaluation.evaluate(params, _env_fn, seeds, learner_lib.make_act_fn(deterministic=True))
  greedy_again = evaluation.evaluate(params, _env_fn, seeds, learner_lib.make_act_fn(deterministic=True),
                                     key=jax.random.PRNGKey(9))
  np.testing.assert_array_equal(greedy, greedy_again)  # the greedy policy ignores the key
  sample = learner_lib.make_act_fn(deterministic=False)
  a = evaluation.evaluate(params, _env_fn, seeds, sample, key=jax.random.PRNGKey(1))
  b = evaluation.evaluate(params, _env_fn, seeds, sample, key=jax.random.PRNGKey(1))
  c = evaluation.evaluate(params, _env_fn, seeds, sample, key=jax.random.PRNGKey(2))
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)
  assert not np.array_equal(a, greedy)
