"""A Discrete action space that does not start at 0 (gymnasium's Discrete(n, start=k)) works everywhere.

The policies emit indices 0..n-1; the env executes index + start, and the actions read back from
the env (the health module's random-policy frames) are stored as indices. The env here refuses any
action outside its space and records the ones it executes, so each path is checked against the
policy's own indices.
"""

import types

import gymnasium as gym
import jax
import numpy as np
import pytest

from conftest import small_config
from lfa_jax import config as config_lib
from lfa_jax import envs
from lfa_jax.agents import actor as actor_lib
from lfa_jax.agents import learner as learner_lib
from lfa_jax.agents import stack
from lfa_jax.agents import lfa_health as health
from lfa_jax.analysis import plots
from lfa_jax.data import framestack
from lfa_jax.nets import networks as nets
from lfa_jax.run import evaluation, export

START, N, SIZE, LENGTH = -1, 3, 16, 6
ENV_ID = "LfaTestShiftedActions-v0"


class ShiftedActionsEnv(gym.Env):
  """[16, 16, 1] frames that change with each action; Discrete(3, start=-1); episodes of 6 steps.

  Every instance is kept in `made`, and each keeps the actions it executed in `executed`.
  """

  metadata = {"render_modes": []}
  made: list = []

  def __init__(self):
    self.observation_space = gym.spaces.Box(0, 255, (SIZE, SIZE, 1), np.uint8)
    self.action_space = gym.spaces.Discrete(N, start=START)
    self.executed, self._t, self._last = [], 0, 0
    ShiftedActionsEnv.made.append(self)

  def _obs(self):
    frame = self.np_random.integers(0, 64, (SIZE, SIZE, 1), dtype=np.uint8)
    frame[:, : 4 * (self._last - START + 1)] += 128  # the last action shows
    return frame

  def reset(self, *, seed=None, options=None):
    super().reset(seed=seed)
    self._t, self._last = 0, START
    return self._obs(), {}

  def step(self, action):
    if not self.action_space.contains(action):
      raise ValueError(f"{action!r} is not in {self.action_space}")
    self.executed.append(int(action))
    self._t, self._last = self._t + 1, int(action)
    return self._obs(), float(action == START), False, self._t >= LENGTH, {}


if ENV_ID not in gym.registry:
  gym.register(ENV_ID, entry_point=ShiftedActionsEnv)

SPACE = gym.spaces.Discrete(N, start=START)
SPEC = nets.ActionSpec.from_space(SPACE)


@pytest.fixture(autouse=True)
def _fresh_registry():
  ShiftedActionsEnv.made.clear()
  yield
  ShiftedActionsEnv.made.clear()


def _env_fn(seed):
  return envs.make_env(ENV_ID, seed, image_size=SIZE)


def _executed() -> list[list[int]]:
  return [env.executed for env in ShiftedActionsEnv.made]


class _Recording:
  """Wraps a `run_episodes` policy and keeps the actions it emits, as indices."""

  def __init__(self, policy):
    self.policy, self.emitted = policy, []

  def __getattr__(self, name):  # the rest of the policy (its action_spec)
    return getattr(self.policy, name)

  def start(self, obs):
    return self.policy.start(obs)

  def act(self, state, obs, t):
    actions, out = self.policy.act(state, obs, t)
    self.emitted.append(np.array(actions))
    return actions, out

  def advance(self, state, out, actions, obs):
    return self.policy.advance(state, out, actions, obs)


def _check_executed_is_emitted_plus_start(rec: _Recording, episodes: int) -> None:
  emitted = np.stack(rec.emitted)  # [steps, K]: every episode runs LENGTH steps
  assert emitted.shape == (LENGTH, episodes)
  assert emitted.min() >= 0 and emitted.max() < N
  assert _executed() == [list(emitted[:, i] + START) for i in range(episodes)]


def test_the_action_spec_maps_indices_to_the_space_and_back():
  assert (SPEC.size, SPEC.start) == (N, START)
  index = np.arange(N, dtype=np.int32)
  np.testing.assert_array_equal(SPEC.to_env(index), [-1, 0, 1])
  assert all(SPACE.contains(SPEC.to_env(np.int32(i))) for i in index)  # one action: a Python int
  assert isinstance(SPEC.to_env(np.int32(2)), int) and SPEC.to_env(np.int32(2)) == 1
  np.testing.assert_array_equal(SPEC.from_env(SPEC.to_env(index)), index)
  assert SPEC.from_env(np.array([-1, 1])).dtype == np.int32
  np.testing.assert_array_equal(actor_lib.to_env_actions(SPEC, index), [-1, 0, 1])  # LFA's training actor
  with pytest.raises(ValueError, match="outside Discrete"):
    SPEC.from_env(np.array([2]))
  box = nets.ActionSpec("continuous", 2, (-1.0, 0.0), (1.0, 1.0))
  np.testing.assert_array_equal(box.to_env(np.array([[-3.0, 0.5]], np.float32)), [[-1.0, 0.5]])
  np.testing.assert_array_equal(box.from_env(np.array([0.25, 1.0])), np.array([0.25, 1.0], np.float32))


def test_lfa_evaluation_executes_index_plus_start():
  params = nets.init(jax.random.PRNGKey(0), (SIZE, SIZE, 1), SPACE, small_config())
  for act_fn in (learner_lib.make_act_fn(deterministic=True), learner_lib.make_act_fn(deterministic=False)):
    ShiftedActionsEnv.made.clear()
    rec = _Recording(evaluation.LatentPolicy(params, act_fn, jax.random.PRNGKey(3)))
    returns = evaluation.run_episodes(rec, _env_fn, [10, 11, 12, 13])
    _check_executed_is_emitted_plus_start(rec, 4)
    np.testing.assert_array_equal(returns, (np.stack(rec.emitted) == 0).sum(0))  # index 0 is the rewarded -1


def test_random_policy_evaluation_covers_every_action_of_the_space():
  rec = _Recording(evaluation.RandomPolicy(SPEC, seed=0))
  evaluation.run_episodes(rec, _env_fn, list(range(20, 28)))
  _check_executed_is_emitted_plus_start(rec, 8)
  assert set(np.concatenate(_executed())) == {-1, 0, 1}


def test_baseline_evaluation_executes_index_plus_start():
  emitted = []

  def act(params, stacks):
    a = (np.arange(len(stacks)) + len(emitted)) % N  # every index, on every env
    emitted.append(a)
    return a.astype(np.int32)

  framestack.evaluate_stacked(act, None, _env_fn, [30, 31, 32], 4, SPEC)
  e = np.stack(emitted)
  assert _executed() == [list(e[:, i] + START) for i in range(3)]
  assert set(e.ravel()) == {0, 1, 2}


def _baseline_config():
  c = small_config()
  c.env_name = ENV_ID
  c.env.image_size = SIZE
  c.train.num_envs, c.train.env_workers = 3, 0
  return config_lib.baseline_config(c, "ppo_stack", frame_stack=2)


def test_baseline_training_envs_execute_index_plus_start():
  run = stack.StackSeed(_baseline_config())
  try:
    assert run.action_spec == SPEC
    run.reset()
    steps = [np.array([0, 1, 2], np.int32), np.array([2, 2, 0], np.int32), run.random_actions(3)]
    for a in steps:
      run.env_step(a)
    assert [env.executed for env in ShiftedActionsEnv.made[-3:]] == [
        [int(s[i]) + START for s in steps] for i in range(3)]
    assert all(0 <= int(x) < N for x in steps[-1])  # random actions are indices too
  finally:
    run.close()


def test_health_frames_store_the_actions_as_indices():
  held = health.collect_frames(lambda seed: ShiftedActionsEnv(), [40, 41], 10)
  executed = np.concatenate(_executed())
  assert set(executed) <= {-1, 0, 1}
  np.testing.assert_array_equal(held.actions, executed - START)
  assert held.actions.dtype == np.int32 and held.actions.min() >= 0 and held.actions.max() < N


def test_the_grid_rollout_executes_index_plus_start(monkeypatch):
  c = small_config()
  c.env_name = ENV_ID
  c.env.image_size = SIZE
  params = nets.init(jax.random.PRNGKey(1), (SIZE, SIZE, 1), SPACE, c)
  monkeypatch.setattr(export, "load_agent", lambda agents, workdir: types.SimpleNamespace(params=params, config=c))
  rec = plots.rollout_frames("unused", 20, 50)
  assert len(rec["obs"]) == LENGTH
  executed = _executed()[-1]
  assert len(executed) == LENGTH and set(executed) <= {-1, 0, 1}
  # The greedy actions of those frames, recomputed, are the executed ones minus start.
  act = learner_lib.make_act_fn(deterministic=True)
  prev_mu, prev_a, first = np.zeros((1, 8), np.float32), np.zeros(1, np.int32), np.ones(1, bool)
  for t, obs in enumerate(rec["obs"]):
    out = act(params, obs[None], prev_mu, prev_a, first, np.float32(0), jax.random.PRNGKey(0))
    assert int(out.action[0]) + START == executed[t]
    prev_mu, prev_a, first = out.mu, out.action, np.zeros(1, bool)
