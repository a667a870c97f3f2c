"""`eval.policy`: how LFA's in-training evaluations (the ones that choose the best checkpoint) act.

'greedy' acts on the policy's mode, 'sample' on draws from it with the keys that `bin/evaluate.py
--policy sample` uses, so an in-training figure and an evaluation of the saved params agree."""

import numpy as np
import pytest

from lfa_jax import agents
from lfa_jax import config as config_lib
from lfa_jax.presets import load_config_file
from lfa_jax.run import evaluation, export


def _config(policy: str):
  c = load_config_file("smoke")
  c.eval.episodes = 3
  c.eval.policy = policy
  return c


def _in_training_and_saved(policy: str):
  """The agent's in-training returns on the selection seeds, and `export.LoadedPolicy.evaluate` of the same params."""
  c = _config(policy)
  agent = agents.make_agent(c, [c.seed], "loop")
  try:
    state = agent.init_state()
    (returns,) = agent.evaluate(state, "select")
    (params,) = agent.params(state)
    seed_config = agent.configs[0]
  finally:
    agent.close()
  seeds = evaluation.env_seeds(seed_config, "select")
  saved = export.LoadedPolicy(seed_config, params, "test", agents.module("lfa")).evaluate(seeds, seed_set="select", policy=policy)
  return np.asarray(returns), np.asarray(saved["returns"])


def test_in_training_evaluation_acts_by_eval_policy_as_the_evaluate_command_does():
  greedy, greedy_saved = _in_training_and_saved("greedy")
  sample, sample_saved = _in_training_and_saved("sample")
  assert greedy.shape == sample.shape == (3,)
  np.testing.assert_array_equal(greedy, greedy_saved)
  np.testing.assert_array_equal(sample, sample_saved)
  # The option is not ignored: at init, the sampled episodes score differently from the greedy ones.
  assert not np.array_equal(greedy, sample)


@pytest.mark.parametrize("algo,policy,message", [
    ("lfa", "mean", "eval.policy must be one of"),
    ("ppo_stack", "sample", "eval.policy 'sample' is for algo 'lfa'"),
])
def test_a_bad_eval_policy_is_refused_naming_the_field(algo, policy, message):
  c = load_config_file("smoke" if algo == "lfa" else f"smoke,{algo}")
  c.eval.policy = policy
  with pytest.raises(ValueError, match=message):
    config_lib.validate(c)
