"""Tests for lfa_jax.agents.actor and lfa_jax.envs.vector with scripted CountingEnvs.

Frames encode (env, episode, t, last action), so every check below is exact:
successor relations, autoreset, the bootstrap values of truncated episodes and
the relabelling of steps lost to a killed worker.
"""

import functools
import os
import signal

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax.agents.actor import Actor, ActOutput, ActorRollout, rollout_targets
from lfa_jax.data.replay import ReplayBuffer
from lfa_jax.envs.vector import CountingEnv, VectorEnv
from lfa_jax.rl import losses

D = 4  # latent width of the stand-in act_fn


def make_act_fn(num_actions: int = 3, continuous: bool = False, clip_prev: bool = True):
  """A jitted stand-in: mu reads the frame, zhat follows the contract, V = bias + slope * t.

  mu = [t, episode, env, last action]; zhat = mu at is_first, else
  [prev_mu.t + 1, prev_mu.episode, prev_mu.env, prev_action], which equals mu
  exactly when prev_mu / prev_action were fed back right. With clip_prev=False a
  continuous prev_action is read as given, so zhat = mu only if it was fed back clipped.
  """

  @jax.jit
  def act_fn(params, obs, prev_mu, prev_action, is_first, noise_scale, key):
    n = obs.shape[0]
    env, ep, t, last = obs.reshape(n, -1)[:, :4].astype(jnp.float32).T
    mu = jnp.stack([t, ep, env, last], -1)
    if continuous:
      prev = jnp.clip(prev_action[:, 0], -1, 1) if clip_prev else prev_action[:, 0]
      prev_a = jnp.round(100 * (prev + 1))
      eps = jax.random.normal(key, (n, num_actions))
      action = 3.0 * noise_scale * eps  # often outside [-1, 1]
      logp = jnp.sum(-0.5 * eps**2 - jnp.log(3.0 * noise_scale) - 0.5 * jnp.log(2 * jnp.pi), -1)
    else:
      prev_a = prev_action.astype(jnp.float32)
      action = jax.random.randint(key, (n,), 0, num_actions).astype(jnp.int32)
      logp = jnp.full((n,), -jnp.log(num_actions))
    step = jnp.stack([prev_mu[:, 0] + 1, prev_mu[:, 1], prev_mu[:, 2], prev_a], -1)
    zhat = jnp.where(is_first[:, None], mu, step)
    value = params["bias"] + params["slope"] * t
    return ActOutput(action, logp, value, mu, zhat)

  return act_fn


def env_fns(lengths, terminate=(), **kw):
  return [functools.partial(CountingEnv, env_id=i, episode_length=n, terminate=i in terminate, **kw)
          for i, n in enumerate(lengths)]


PARAMS = {"bias": jnp.float32(10.0), "slope": jnp.float32(0.5)}
ACT_FN = make_act_fn()  # shared, so tests with equal shapes compile it once


def decode(obs):
  """(env, episode, t, last action) of u8[..., *obs_shape] frames."""
  flat = obs.reshape(*obs.shape[:2], -1).astype(int)
  return flat[..., 0], flat[..., 1], flat[..., 2], flat[..., 3]


def check_transitions(r: ActorRollout, executed=None):
  """Every step's successor is the next frame of its episode, or a fresh episode after an end."""
  env, ep, t, last = decode(r.obs)
  executed = r.actions if executed is None else executed
  T, N = r.rewards.shape
  nxt = np.concatenate([r.obs[1:], r.last_obs[None]], 0)
  env1, ep1, t1, last1 = decode(nxt)
  first1 = np.concatenate([r.is_first[1:], np.zeros((1, N), bool)], 0)
  ended = r.terminated | r.truncated
  cont = ~ended
  np.testing.assert_array_equal(env1, env)
  np.testing.assert_array_equal((ep1 == ep)[cont], True)
  np.testing.assert_array_equal(t1[cont], t[cont] + 1)
  np.testing.assert_array_equal(last1[cont], executed[cont])
  np.testing.assert_array_equal(first1[:-1], ended[:-1])
  np.testing.assert_array_equal(t1[ended], 0)
  np.testing.assert_array_equal(r.is_first, t == 0)


@pytest.mark.parametrize("env_thread", [True, False])
def test_sync_rollout_shapes_autoreset_and_latent_chain(env_thread):
  with Actor(env_fns([3, 4, 5, 7]), ACT_FN, rollout_len=12, num_workers=0, env_thread=env_thread,
             latent_dim=D) as actor:
    r = actor.collect(PARAMS, 0.1, jax.random.key(0))
    r2 = actor.collect(PARAMS, 0.1, jax.random.key(1))
  T, N = 12, 4
  chex.assert_shape([r.obs], (T, N, 8, 8, 1))
  chex.assert_shape([r.rewards, r.logp, r.values, r.final_values, r.episode_return], (T, N))
  chex.assert_shape([r.mu, r.zhat], (T, N, D))
  chex.assert_shape([r.actions], (T, N))
  chex.assert_shape([r.last_value], (N,))
  assert r.obs.dtype == np.uint8 and r.actions.dtype == np.int32 and r.values.dtype == np.float32
  check_transitions(r)
  check_transitions(r2)
  np.testing.assert_array_equal(r2.obs[0], r.last_obs)
  np.testing.assert_array_equal(r.zhat, r.mu)  # prev_mu / prev_action fed back, zhat = mu at starts
  np.testing.assert_array_equal(r2.zhat, r2.mu)
  assert not r.terminated.any()
  # A truncated episode bootstraps from its true final frame: V = 10 + 0.5 * length.
  t_env = np.broadcast_to(np.array([3, 4, 5, 7]), (T, N))
  np.testing.assert_allclose(r.final_values[r.truncated], 10 + 0.5 * t_env[r.truncated])
  assert np.all(r.final_values[~r.truncated] == 0)
  np.testing.assert_allclose(r.last_value, 10 + 0.5 * decode(r.last_obs[None])[2][0])
  assert sorted(r.episodes()) == sorted([(3.0, 3)] * 4 + [(4.0, 4)] * 3 + [(5.0, 5)] * 2 + [(7.0, 7)])
  assert jax.tree.structure(r) == jax.tree.structure(r2)  # a pytree of fixed shapes


def test_rollouts_after_the_first_compile_nothing():
  compiles = []

  def listener(event, duration, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
      compiles.append(kwargs.get("fun_name"))

  with Actor(env_fns([2, 3]), ACT_FN, rollout_len=7, num_workers=0, latent_dim=D) as actor:
    actor.collect(PARAMS, 0.1, jax.random.key(0))  # both envs truncate: final values too
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
      for k in range(3):
        actor.collect(PARAMS, np.float32(0.05 * k), jax.random.key(k))
    finally:
      jax.monitoring.unregister_event_duration_listener(listener)
  assert compiles == []


def gae_python(rewards, discounts, values, lam):
  """Plain-python GAE of one env's trajectory."""
  adv, a = [0.0] * len(rewards), 0.0
  for t in reversed(range(len(rewards))):
    delta = rewards[t] + discounts[t] * values[t + 1] - values[t]
    a = delta + discounts[t] * lam * a
    adv[t] = a
  return np.array(adv)


def hand_return(t0, length, steps_left, terminate, gamma, bias, slope):
  """Discounted return from step t0 of an episode of `length` with reward 1.

  The episode ends after length - t0 more steps unless the rollout ends first
  (steps_left); a truncated end and the rollout end both bootstrap from V of
  the observation reached, V(t) = bias + slope * t.
  """
  n = min(length - t0, steps_left)
  ret = sum(gamma**j for j in range(n))
  if n == length - t0 and terminate:
    return ret
  return ret + gamma**n * (bias + slope * (t0 + n))


@pytest.mark.parametrize("slope", [0.0, 0.5])
def test_gae_inputs_reproduce_hand_returns(slope):
  gamma, T = 0.9, 13
  lengths, terminate = [5, 4, 6, 3], {1, 3}
  params = {"bias": jnp.float32(10.0), "slope": jnp.float32(slope)}
  with Actor(env_fns(lengths, terminate), ACT_FN, rollout_len=T, num_workers=1,
             env_groups=2, latent_dim=D) as actor:
    actor.collect(params, 0.1, jax.random.key(0))  # start mid-episode in the second rollout
    r = actor.collect(params, 0.1, jax.random.key(1))
  check_transitions(r)
  assert r.terminated[:, [1, 3]].any() and r.truncated[:, [0, 2]].any()
  assert not r.terminated[:, [0, 2]].any() and not r.truncated[:, [1, 3]].any()
  inputs = rollout_targets(r, gamma)
  chex.assert_shape(inputs.values, (T + 1, 4))
  _, _, t_obs, _ = decode(r.obs)
  for n, length in enumerate(lengths):
    adv = gae_python(inputs.rewards[:, n], inputs.discounts[:, n], inputs.values[:, n], lam=1.0)
    returns = adv + r.values[:, n]
    expected = [hand_return(t_obs[t, n], length, T - t, n in terminate, gamma, 10.0, slope)
                for t in range(T)]
    np.testing.assert_allclose(returns, expected, rtol=1e-5)


def test_continuous_actions_are_clipped_for_the_env_and_stored_unclipped():
  fns = env_fns([6, 6], continuous=True, num_actions=3)
  with Actor(fns, make_act_fn(3, continuous=True), rollout_len=10, num_workers=0, latent_dim=D) as actor:
    r = actor.collect(PARAMS, 1.0, jax.random.key(2))
  chex.assert_shape([r.actions, r.env_actions], (10, 2, 3))
  assert r.actions.dtype == np.float32 and np.abs(r.actions).max() > 1.0
  executed = np.round(100 * (np.clip(r.actions[..., 0], -1, 1) + 1)).astype(int)
  check_transitions(r, executed)
  np.testing.assert_array_equal(r.zhat, r.mu)
  np.testing.assert_array_equal(r.env_actions, np.clip(r.actions, -1, 1))
  np.testing.assert_array_equal(r.noise_std, np.full((10, 2), 1.0, np.float32))


def test_predictor_and_replay_see_the_executed_actions():
  """prev_action fed back and the replay's actions are the clipped ones; PPO keeps the unclipped."""
  fns = env_fns([6, 6], continuous=True, num_actions=3)
  act_fn = make_act_fn(3, continuous=True, clip_prev=False)
  with Actor(fns, act_fn, rollout_len=10, num_workers=0, latent_dim=D) as actor:
    r = actor.collect(PARAMS, 1.0, jax.random.key(2))
  assert np.abs(r.actions).max() > 1.0 and np.abs(r.env_actions).max() <= 1.0
  np.testing.assert_array_equal(r.zhat, r.mu)  # zhat read the clipped prev_action
  replay = ReplayBuffer(100)
  replay.add(*r.replay_inputs())
  _, stored, _ = replay.sample(np.random.default_rng(0), 64)
  assert np.abs(stored).max() <= 1.0
  seen = {tuple(a) for a in r.env_actions.reshape(-1, 3)}
  assert all(tuple(a) in seen for a in stored)


def test_discrete_rollout_has_env_actions_and_no_noise():
  with Actor(env_fns([3, 4]), ACT_FN, rollout_len=5, num_workers=0, env_groups=1, latent_dim=D) as actor:
    r = actor.collect(PARAMS, 0.3, jax.random.key(0))
  np.testing.assert_array_equal(r.env_actions, r.actions)
  np.testing.assert_array_equal(r.noise_std, 0.0)


def test_worker_killed_mid_rollout_is_restarted_and_labelled(caplog):
  calls, victim = [0], []
  inner = ACT_FN

  def killing_act_fn(*args):
    calls[0] += 1
    if calls[0] == 9:  # act_fn of group 0 at step 4 (no episode ends before then)
      os.kill(victim[0], signal.SIGKILL)
    return inner(*args)

  T, N = 10, 4
  # 20 ms per env step keeps group 1's step 3 in the worker when the kill lands.
  fns = env_fns([7, 8, 9, 10], step_cost_s=0.02)
  with Actor(fns, killing_act_fn, rollout_len=T, num_workers=1, env_groups=2, latent_dim=D,
             seed=7) as actor:
    victim.append(actor.vec.worker_pids[0])
    r = actor.collect(PARAMS, 0.1, jax.random.key(3))
    r2 = actor.collect(PARAMS, 0.1, jax.random.key(4))
    assert actor.vec.worker_pids[0] != victim[0]
  assert "restarting" in caplog.text
  assert int(r.timing.restarts) == 1 and int(r2.timing.restarts) == 0
  # Group 0's step 4 went to the dead worker; group 1 lost its step 3 (in the
  # worker at the kill) or, had that reply already arrived, its step 4.
  step_lost = np.argmax(r.crashed, axis=0)
  np.testing.assert_array_equal(r.crashed.sum(0), 1)
  np.testing.assert_array_equal(step_lost[:2], 4)
  assert step_lost[2] == step_lost[3] and step_lost[2] in (3, 4)
  assert not r2.crashed.any()
  # A lost step ends its episode by truncation, bootstrapped from its own (last good) frame.
  assert np.all(r.truncated[r.crashed]) and not np.any(r.terminated[r.crashed])
  assert np.all(r.rewards[r.crashed] == 0)
  np.testing.assert_array_equal(r.final_values[r.crashed], r.values[r.crashed])
  assert not r.episodes()  # the cut episodes are not reported as finished
  # The restarted envs start fresh episodes, reset with new seeds (pixel 4), and continue exactly.
  for n in range(N):
    frame = r.obs[step_lost[n] + 1, n].reshape(-1)
    assert r.is_first[step_lost[n] + 1, n] and frame[0] == n and frame[1] == 0 and frame[2] == 0
    assert frame[4] != 0
  check_transitions(r)
  check_transitions(r2)
  np.testing.assert_array_equal(r.zhat, r.mu)
  # The replay buffer never pairs a frame with the reset frame that replaced it.
  buf = ReplayBuffer(capacity=2 * T * N)
  buf.add(r.obs, r.actions, r.is_first)
  buf.add(r2.obs, r2.actions, r2.is_first)
  firsts = np.concatenate([r.is_first, r2.is_first])[1:]
  assert buf.num_valid_pairs == (2 * T - 1) * N - firsts.sum()
  for o, a, o1 in buf.iterate_epoch(np.random.default_rng(0), 1):
    (e0, p0, t0, _), (e1, p1, t1, a1) = decode(o[None]), decode(o1[None])
    assert (e0, p0, t0 + 1, a) == (e1, p1, t1, a1)


def test_act_fn_error_mid_rollout_leaves_the_actor_usable():
  calls = [0]

  def flaky_act_fn(*args):
    calls[0] += 1
    if calls[0] == 5:  # group 0 of step 2, while group 1 is in flight
      raise FloatingPointError("boom")
    return ACT_FN(*args)

  with Actor(env_fns([3, 4, 5, 6]), flaky_act_fn, rollout_len=6, num_workers=1, env_groups=2,
             latent_dim=D) as actor:
    with pytest.raises(FloatingPointError):
      actor.collect(PARAMS, 0.1, jax.random.key(0))
    r = actor.collect(PARAMS, 0.1, jax.random.key(1))
  np.testing.assert_array_equal(r.is_first[0], True)  # restarted from reset envs
  check_transitions(r)
  np.testing.assert_array_equal(r.zhat, r.mu)


def test_vector_env_reports_a_restart_to_envs_not_in_flight():
  with VectorEnv(env_fns([5, 5, 5, 5]), num_workers=1, restart_seed=3) as vec:
    vec.reset()
    os.kill(vec.worker_pids[0], signal.SIGKILL)
    vec.step_async(np.zeros(2, np.int64), 0, 2)  # to a dead worker
    res = vec.step_wait()
    np.testing.assert_array_equal(res.crashed, [True, True])
    res = vec.step(np.ones(4, np.int64))  # envs 2, 3 learn of the restart now
    np.testing.assert_array_equal(res.crashed, [False, False, True, True])
    _, _, t, last = decode(res.obs[None])
    np.testing.assert_array_equal(t[0], [1, 1, 0, 0])
    np.testing.assert_array_equal(last[0], [1, 1, 0, 0])
    res = vec.step(np.ones(4, np.int64))
    assert not res.crashed.any()
    np.testing.assert_array_equal(decode(res.obs[None])[2][0], [2, 2, 1, 1])


def test_vector_env_restarts_a_hung_worker(caplog):
  fns = env_fns([5, 5], step_cost_s=5.0)  # each step outlasts the timeout
  with VectorEnv(fns, num_workers=1, step_timeout=0.3, max_restarts=1) as vec:
    vec.reset()
    res = vec.step(np.zeros(2, np.int64))
    np.testing.assert_array_equal(res.crashed, True)
    assert vec.num_restarts == 1 and "hung" in caplog.text
    with pytest.raises(RuntimeError, match="max_restarts=1"):
      vec.step(np.zeros(2, np.int64))
    with pytest.raises(RuntimeError, match="max_restarts=1"):  # and stays failed
      vec.step(np.zeros(2, np.int64))


def test_pipelined_mode_has_one_update_of_lag():
  act_fn = ACT_FN
  with Actor(env_fns([4, 6]), act_fn, rollout_len=5, num_workers=0, mode="pipelined",
             latent_dim=D) as actor:
    key = jax.random.key(5)
    actor.update_params({"bias": jnp.float32(0.0), "slope": jnp.float32(0.0)}, 0.1, key)
    rollouts = []
    for k in range(4):
      rollouts.append(actor.get(timeout=30))
      actor.update_params({"bias": jnp.float32(k + 1), "slope": jnp.float32(0.0)}, 0.1, key)
    with pytest.raises(RuntimeError, match="collect"):
      actor.collect(PARAMS, 0.1, key)
  used = [float(r.values[0, 0]) for r in rollouts]
  assert used[0] == 0.0 and used[1] in (0.0, 1.0)  # rollout 1 may start before update 1
  for k in range(2, 4):
    assert used[k] in (k - 1, k)
  assert [int(r.timing.params_version) for r in rollouts] == used
  for a, b in zip(rollouts, rollouts[1:]):
    np.testing.assert_array_equal(b.obs[0], a.last_obs)  # the envs just continue
    check_transitions(b)
  assert all(float(r.timing.learner_wait_s) >= 0 for r in rollouts)


def test_pipelined_get_without_update_fails_fast():
  with Actor(env_fns([4, 4]), ACT_FN, rollout_len=3, num_workers=0, mode="pipelined",
             latent_dim=D) as actor:
    actor.update_params(PARAMS, 0.1, jax.random.key(6))
    actor.get(timeout=30)
    actor.get(timeout=30)  # rollout 1 also uses update 0
    with pytest.raises(RuntimeError, match="update_params"):
      actor.get(timeout=30)


def test_random_mode_is_seeded_and_policy_acting_starts_fresh():
  def run(seed):
    with Actor(env_fns([3, 5, 4]), ACT_FN, rollout_len=4, num_workers=0, seed=seed,
               latent_dim=D) as actor:
      rr = actor.collect_random(10)  # ceil(10 / 3) = 4 steps
      rr2 = actor.collect_random(3)
      r = actor.collect(PARAMS, 0.1, jax.random.key(0))
    return rr, rr2, r

  rr, rr2, r = run(11)
  chex.assert_shape([rr.obs], (4, 3, 8, 8, 1))
  chex.assert_shape([rr.actions, rr.rewards], (4, 3))
  assert set(np.unique(rr.actions)) <= {0, 1, 2}
  # One rollout type: a random rollout leaves the policy's fields empty, a policy rollout fills them.
  assert all(getattr(rr, f) is None for f in ("logp", "values", "mu", "zhat", "last_value", "env_actions"))
  assert all(getattr(r, f) is not None for f in ("logp", "values", "mu", "zhat", "last_value", "env_actions"))
  np.testing.assert_array_equal(rr2.obs[0], rr.last_obs)
  env, ep, t, last = decode(np.concatenate([rr.obs[1:], rr.last_obs[None]]))
  cont = ~(rr.terminated | rr.truncated)
  np.testing.assert_array_equal(last[cont], rr.actions[cont])
  np.testing.assert_array_equal(r.is_first[0], True)  # reset when policy acting begins
  np.testing.assert_array_equal(run(11)[0].actions, rr.actions)
  assert not np.array_equal(run(12)[0].actions, rr.actions)


def test_bad_act_fn_output_is_a_clear_error():
  with Actor(env_fns([4, 4]), ACT_FN, rollout_len=2, num_workers=0, latent_dim=8) as actor:
    with pytest.raises(ValueError, match="latent_dim=8"):
      actor.collect(PARAMS, 0.1, jax.random.key(0))
  with pytest.raises(ValueError, match="env_groups"):
    Actor(env_fns([4, 4, 4]), ACT_FN, rollout_len=2, num_workers=0, env_groups=2)


def test_make_env_toy_if_available():
  envs = pytest.importorskip("lfa_jax.envs")
  if not hasattr(envs, "make_env"):
    pytest.skip("lfa_jax.envs.make_env is not there yet")
  fns = [functools.partial(envs.make_env, "toy", seed=s) for s in range(2)]
  with Actor(fns, ACT_FN, rollout_len=2, num_workers=0, latent_dim=D) as actor:
    rr = actor.collect_random(8)
  assert rr.obs.dtype == np.uint8 and rr.obs.shape[:2] == (4, 2)


# ----------------------------------------------------------------------------- crashed steps


def _scripted_rollout(crashed_at=2, gamma=0.9):
  """One env, 5 steps, V(obs_t) = t + 1, reward 1 a step; the transition of step `crashed_at` was lost."""
  T, N = 5, 1
  z = lambda dtype=np.float32: np.zeros((T, N), dtype)
  crashed = z(bool)
  crashed[crashed_at] = True
  values = np.arange(1, T + 1, dtype=np.float32)[:, None]
  rewards = np.ones((T, N), np.float32)
  rewards[crashed] = 0.0  # as the actor labels a lost step
  final_values = np.where(crashed, values, 0.0).astype(np.float32)
  is_first = z(bool)
  is_first[0] = True
  is_first[crashed_at + 1] = True
  return ActorRollout(obs=np.zeros((T, N, 2, 2, 1), np.uint8), actions=np.zeros((T, N), np.int32), rewards=rewards,
                      terminated=z(bool), truncated=crashed.copy(), is_first=is_first, crashed=crashed, logp=z(),
                      values=values, mu=np.zeros((T, N, D), np.float32), zhat=np.zeros((T, N, D), np.float32),
                      final_values=final_values, last_value=np.full((N,), 6.0, np.float32),
                      last_obs=np.zeros((N, 2, 2, 1), np.uint8), start_prev_mu=np.zeros((N, D), np.float32),
                      start_prev_action=np.zeros((N,), np.int32), episode_return=z(), episode_length=z(np.int32),
                      timing=None, env_actions=np.zeros((T, N), np.int32), noise_std=z())


def test_a_crashed_step_has_no_advantage_and_is_masked_out():
  gamma = 0.9
  r = _scripted_rollout(crashed_at=2, gamma=gamma)
  g = rollout_targets(r, gamma)
  np.testing.assert_array_equal(g.mask[:, 0], [1, 1, 0, 1, 1])
  adv = gae_python(g.rewards[:, 0], g.discounts[:, 0], g.values[:, 0], lam=1.0)
  returns = adv + r.values[:, 0]
  assert adv[2] == 0  # no (gamma - 1) V target for a transition that never happened
  # Step 1 bootstraps from the last good observation obs[2]; step 0 chains through step 1.
  np.testing.assert_allclose(returns[1], 1.0 + gamma * 3.0, rtol=1e-6)
  np.testing.assert_allclose(returns[0], 1.0 + gamma * (1.0 + gamma * 3.0), rtol=1e-6)
  np.testing.assert_allclose(returns[3], 1.0 + gamma * (1.0 + gamma * 6.0), rtol=1e-6)  # the fresh episode


def test_ppo_leaves_masked_samples_out_of_every_term(small_params, batches, action_specs):
  spec = action_specs["discrete"]
  params = small_params["discrete"]
  m = 8
  x = batches.normal(m, 16)
  base = losses.PPOBatch(x, batches.actions(spec, (m,)), batches.normal(m, offset=-1.0), batches.normal(m),
                         batches.normal(m))
  mask = np.ones(m, np.float32)
  mask[3] = 0.0
  garbled = jax.tree_util.tree_map(lambda a: np.array(a, copy=True), base)
  garbled.x[3] += 100.0
  garbled.advantages[3], garbled.returns[3], garbled.logp[3] = 1e3, -1e3, 5.0
  kept = jax.tree_util.tree_map(lambda a: np.delete(a, 3, axis=0), base)
  loss = lambda b: losses.ppo_loss(params, b, 0.2, 0.5, 0.01, True, 0.5)
  want, want_m = loss(kept)
  for b in (base, garbled):
    got, got_m = loss(b._replace(mask=mask))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    for k in want_m:
      np.testing.assert_allclose(got_m[k], want_m[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_ppo_update_ignores_what_a_masked_step_holds(learners, fresh_state, batches, host_copy):
  from lfa_jax.nets import networks as nets
  learner = learners["discrete"]
  ro = batches.rollout(nets.ActionSpec("discrete", 3))
  mask = np.ones_like(ro.rewards)
  mask[3, 1] = 0.0
  outs = []
  for garbage in (0.0, 50.0):
    x = np.array(ro.x, copy=True)
    x[3, 1] += garbage  # its policy input: only the loss reads it
    state, _, _ = learner.policy_update(fresh_state("discrete"), ro._replace(x=x, mask=mask))
    outs.append(host_copy(state.params.actor))
  for a, b in zip(jax.tree_util.tree_leaves(outs[0]), jax.tree_util.tree_leaves(outs[1])):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
