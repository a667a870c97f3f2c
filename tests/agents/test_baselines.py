"""Frame-stack baselines: stacking and replay at episode ends, SAC maths against hand and numerical
computations, target and temperature updates, PPO gradients into the CNN, bad input, and short learning runs
in the training loop (`lfa_jax.run.loop`, agents `lfa_jax.agents.ppo_stack` / `sac_stack`), seeds in lockstep
included."""

import json
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax import agents
from lfa_jax import config as config_lib
from lfa_jax import presets
from lfa_jax.agents import ppo_stack, sac_stack, stack
from lfa_jax.data import framestack
from lfa_jax.envs import toy
from lfa_jax.nets import networks as nets
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import export
from lfa_jax.run import layout, loop
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.rl import losses
from lfa_jax.rl.rollout import PPORollout
from lfa_jax.rl import schedules
from lfa_jax.rl import frozen

from conftest import small_config

K = 4
FRAME = (16, 16, 1)
STACK = (16, 16, 4)
DISCRETE = nets.ActionSpec("discrete", 3)
CONTINUOUS = nets.ActionSpec("continuous", 3, (-1.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # CarRacing's bounds
SPECS = {"discrete": DISCRETE, "continuous": CONTINUOUS}


def _config(algo="sac_stack", **sac):
  c = small_config()
  c.algo = algo
  c.env.frame_stack = K
  for k, v in sac.items():
    c.sac[k] = v
  return c


def _sac_state(kind, **sac):
  c = _config(**sac)
  spec = sac_stack.make_spec(STACK, SPECS[kind], c)
  params = sac_stack.init_params(jax.random.PRNGKey(0), spec, float(c.sac.init_alpha))
  return c, sac_stack.init_state(jax.random.PRNGKey(1), params, c)


def _transitions(rng, kind, b=8):
  spec = SPECS[kind]
  obs = lambda: rng.integers(0, 256, (b, *STACK)).astype(np.uint8)
  if spec.discrete:
    actions = rng.integers(0, spec.size, b).astype(np.int32)
  else:
    actions = rng.uniform(spec.low, spec.high, (b, spec.size)).astype(np.float32)
  return framestack.Transitions(obs(), actions, rng.normal(size=b).astype(np.float32),
                                (rng.uniform(size=b) < 0.3).astype(np.float32), obs())


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_shapes_and_dtypes(kind):
  rng = np.random.default_rng(0)
  spec = SPECS[kind]
  stacks = rng.integers(0, 256, (5, *STACK)).astype(np.uint8)
  c = _config("ppo_stack")
  params = ppo_stack.init_params(jax.random.PRNGKey(0), ppo_stack.make_spec(STACK, spec, c))
  out = ppo_stack.act(params, stacks, jnp.float32(0.1), jax.random.PRNGKey(1))
  chex.assert_shape(ppo_stack.features(params, stacks), (5, 2 * c.net.latent_dim))
  chex.assert_shape([out.logp, out.value], (5,))
  chex.assert_type([out.logp, out.value], jnp.float32)
  chex.assert_shape(out.action, (5,) if spec.discrete else (5, spec.size))
  chex.assert_type(out.action, jnp.int32 if spec.discrete else jnp.float32)
  _, state = _sac_state(kind)
  for a in (sac_stack.act(state.params, stacks, jax.random.PRNGKey(2)), sac_stack.act_deterministic(state.params, stacks)):
    chex.assert_shape(a, (5,) if spec.discrete else (5, spec.size))
    chex.assert_type(a, jnp.int32 if spec.discrete else jnp.float32)
    if not spec.discrete:
      assert np.all(np.asarray(a) >= spec.low) and np.all(np.asarray(a) <= spec.high)
  # The encoder is LFA's, with the stack as input channels: only the first conv grows.
  lfa = nets.init(jax.random.PRNGKey(0), FRAME, spec, small_config())
  assert jax.tree_util.tree_map(jnp.shape, params.encoder)["Dense_0"] == jax.tree_util.tree_map(
      jnp.shape, lfa.encoder)["Dense_0"]
  with pytest.raises(ValueError, match="stacks must have shape"):
    ppo_stack.features(params, stacks[..., :1])


# ----------------------------------------------------------------------------- input normalisation


def _standardised_frames(obs: np.ndarray, channels: int) -> np.ndarray:
  """A numpy reference of LFA's 'frame' input: every frame of the stack (`channels` channels each),
  channel by channel, shifted to mean 0 and scaled to std 1 (std floored at nets.FRAME_STD_FLOOR)."""
  x = obs.astype(np.float64) / 255.0
  out = np.empty_like(x)
  for j in range(x.shape[-1] // channels):
    for c in range(channels):
      ch = j * channels + c
      frame = x[..., ch]
      mean = frame.mean(axis=(1, 2), keepdims=True)
      std = frame.std(axis=(1, 2), keepdims=True)
      out[..., ch] = (frame - mean) / np.maximum(std, nets.FRAME_STD_FLOOR)
  return out.astype(np.float32)


def _stacks_of_uneven_frames(rng, channels: int, b: int = 5) -> np.ndarray:
  """u8 [b, 16, 16, K * channels]: each frame with a brightness and contrast of its own."""
  lo = rng.integers(0, 100, (b, 1, 1, K * channels))
  span = rng.integers(30, 155, (b, 1, 1, K * channels))
  return (lo + rng.uniform(size=(b, 16, 16, K * channels)) * span).astype(np.uint8)


@pytest.mark.parametrize("channels", [1, 3])
def test_stack_features_normalise_each_frame_as_lfas_encoder_input(channels):
  """`stack.features`: 'frame' feeds the encoder each frame of the stack standardised on its own (a numpy
  reference), so a per-frame change of brightness and contrast leaves the features as they were;
  'none' is exactly pixels / 255, as the baselines had it before they read net.input_norm."""
  rng = np.random.default_rng(0)
  shape = (16, 16, K * channels)
  c = _config("ppo_stack")
  encoder = stack.encoder_module(c, shape)
  params = encoder.init(jax.random.PRNGKey(0), jnp.zeros((1, *shape), jnp.float32))["params"]
  apply = lambda x: np.concatenate([np.asarray(a) for a in encoder.apply({"params": params}, jnp.asarray(x))], -1)
  obs = _stacks_of_uneven_frames(rng, channels)

  frame = np.asarray(stack.features(encoder, params, obs, "frame"))
  np.testing.assert_allclose(frame, apply(_standardised_frames(obs, channels)), atol=2e-5, rtol=1e-4)
  none = np.asarray(stack.features(encoder, params, obs, "none"))
  np.testing.assert_array_equal(none, apply(obs.astype(np.float32) / 255.0))
  assert np.abs(frame - none).max() > 1e-3

  # Each frame brightened or darkened and its contrast changed on its own, still inside [0, 1].
  gain = np.repeat(rng.uniform(0.4, 0.9, (len(obs), 1, 1, K)), channels, axis=-1)
  offset = np.repeat(rng.uniform(0.0, 0.1, (len(obs), 1, 1, K)), channels, axis=-1)
  changed = (offset + gain * obs / 255.0).astype(np.float32)
  np.testing.assert_allclose(np.asarray(stack.features(encoder, params, changed, "frame")), frame, atol=2e-4, rtol=1e-3)
  assert np.abs(np.asarray(stack.features(encoder, params, changed, "none")) - none).max() > 1e-3
  with pytest.raises(ValueError, match="input_norm"):
    stack.features(encoder, params, obs, "batch")


@pytest.mark.parametrize("input_norm", ["frame", "none"])
def test_both_baselines_read_net_input_norm(input_norm):
  """ppo_stack's and sac_stack's features are `stack.features` under the config's net.input_norm."""
  rng = np.random.default_rng(1)
  obs = _stacks_of_uneven_frames(rng, 1)
  c = _config("ppo_stack")
  c.net.input_norm = input_norm
  x = _standardised_frames(obs, 1) if input_norm == "frame" else obs.astype(np.float32) / 255.0
  encoder = stack.encoder_module(c, STACK)

  def reference(enc_params):
    return np.concatenate([np.asarray(a) for a in encoder.apply({"params": enc_params}, jnp.asarray(x))], -1)

  ppo_params = ppo_stack.init_params(jax.random.PRNGKey(0), ppo_stack.make_spec(STACK, DISCRETE, c))
  assert ppo_params.spec.input_norm == input_norm
  np.testing.assert_allclose(np.asarray(ppo_stack.features(ppo_params, obs)), reference(ppo_params.encoder),
                             atol=2e-5, rtol=1e-4)
  c.algo = "sac_stack"
  spec = sac_stack.make_spec(STACK, DISCRETE, c)
  sac_params = sac_stack.init_params(jax.random.PRNGKey(0), spec, float(c.sac.init_alpha))
  assert spec.input_norm == input_norm
  np.testing.assert_allclose(np.asarray(sac_stack.features(spec, sac_params.encoder, obs)),
                             reference(sac_params.encoder), atol=2e-5, rtol=1e-4)


# ----------------------------------------------------------------------------- frame stacks


def _frame(i):
  """A 2x2x1 frame holding the integer id i (two base-256 digits)."""
  f = np.zeros((2, 2, 1), np.uint8)
  f[0, 0, 0], f[0, 1, 0] = divmod(i, 256)
  return f


def _ids(stack):
  """[..., 2, 2, k] stack -> [..., k] ids, oldest first."""
  return stack[..., 0, 0, :].astype(np.int64) * 256 + stack[..., 0, 1, :]


def test_frame_stacker_starts_each_episode_with_its_own_frame():
  st = framestack.FrameStacker(2, (2, 2, 1), K)
  s = st.reset(np.stack([_frame(1), _frame(100)]))
  assert s.shape == (2, 2, 2, K) and s.dtype == np.uint8
  np.testing.assert_array_equal(_ids(s), [[1] * 4, [100] * 4])
  for i in range(2, 6):
    s = st.step(np.stack([_frame(i), _frame(100 + i)]), np.zeros(2, bool))
  np.testing.assert_array_equal(_ids(s), [[2, 3, 4, 5], [102, 103, 104, 105]])
  np.testing.assert_array_equal(_ids(st.final(np.stack([_frame(6), _frame(106)]))), [[3, 4, 5, 6], [103, 104, 105, 106]])
  s = st.step(np.stack([_frame(50), _frame(106)]), np.array([True, False]))  # env 0 starts a new episode
  np.testing.assert_array_equal(_ids(s), [[50] * 4, [103, 104, 105, 106]])
  s = st.step(np.stack([_frame(51), _frame(107)]), np.zeros(2, bool))
  np.testing.assert_array_equal(_ids(s)[0], [50, 50, 50, 51])


def test_replay_stacks_never_cross_episodes_and_bootstrap_from_the_final_frame():
  """Simulated episodes (ends, truncations, a crash) through a ring that wraps; every sampled stack is checked."""
  rng = np.random.default_rng(0)
  n, slots = 2, 23
  replay = framestack.StackReplay(n * slots, n, (2, 2, 1), K)
  table = {}  # frame id -> (stream, episode, t, is_final)
  next_id = [1]

  def new(stream, ep, t, final=False):
    i = next_id[0]
    next_id[0] += 1
    table[i] = (stream, ep, t, final)
    return i

  ep, t = [0, 1000], [0, 0]
  cur = [new(s, ep[s], 0) for s in range(n)]
  replay.start(np.stack([_frame(i) for i in cur]))
  terminated_ids = set()
  for step in range(120):
    actions = np.array(cur, np.int32)  # the action taken on a frame is its id
    rewards = np.array(cur, np.float32)
    term, trunc, crashed = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    obs, final = [], []
    for s in range(n):
      u = rng.uniform()
      if step == 40 and s == 1:
        crashed[s] = True
      elif u < 0.08:
        term[s] = True
      elif u < 0.16:
        trunc[s] = True
      if term[s] or trunc[s]:
        if term[s]:
          terminated_ids.add(cur[s])
        final.append(new(s, ep[s], t[s] + 1, final=True))
      else:
        final.append(0)
      if term[s] or trunc[s] or crashed[s]:
        ep[s] += 1
        t[s] = 0
      else:
        t[s] += 1
      cur[s] = new(s, ep[s], t[s])
      obs.append(cur[s])
      final[-1] = final[-1] or cur[s]
    replay.add(actions, rewards, term, trunc, np.stack([_frame(i) for i in obs]),
               np.stack([_frame(i) for i in final]), crashed)
  assert next_id[0] > n * slots  # the ring wrapped
  assert 0 < len(replay) < n * slots
  b = replay.sample(np.random.default_rng(1), 4000)
  assert b.obs.shape == (4000, 2, 2, K) and b.obs.dtype == np.uint8
  for obs_ids, act, rew, done, nxt_ids in zip(_ids(b.obs), b.actions, b.rewards, b.terminated, _ids(b.next_obs)):
    stream, episode, t_now, is_final = table[obs_ids[-1]]
    assert not is_final and act == obs_ids[-1] and rew == obs_ids[-1]
    assert [table[i][:2] for i in obs_ids] == [(stream, episode)] * K  # no frame of another episode
    assert [table[i][2] for i in obs_ids] == [max(0, t_now - (K - 1 - j)) for j in range(K)]
    assert [table[i][:2] for i in nxt_ids] == [(stream, episode)] * K
    assert [table[i][2] for i in nxt_ids] == [max(0, t_now + 1 - (K - 1 - j)) for j in range(K)]
    assert done == float(obs_ids[-1] in terminated_ids)
  # The crashed step left no transition.
  assert all(table[i][3] is False for i in _ids(b.obs)[:, -1])
  state = replay.state_dict()
  again = framestack.StackReplay(n * slots, n, (2, 2, 1), K)
  again.load_state_dict({k: np.array(v) for k, v in state.items()})
  assert len(again) == len(replay) - int(sum(replay.valid[s, replay.last_slot(s)] for s in range(n)))


# ----------------------------------------------------------------------------- SAC maths


def test_squashed_log_prob_matches_a_numerical_change_of_variables():
  rng = np.random.default_rng(0)
  low, high = np.array(CONTINUOUS.low), np.array(CONTINUOUS.high)
  mean = rng.normal(size=(64, 3)).astype(np.float32)
  log_std = rng.uniform(-1.5, 0.5, (64, 3)).astype(np.float32)
  u = (mean + np.exp(log_std) * rng.normal(size=(64, 3))).astype(np.float32)
  u = np.clip(u, -3.0, 3.0)  # keep the float64 finite differences well conditioned
  a = np.asarray(sac_stack.squash(jnp.asarray(u), low, high), np.float64)
  assert np.all(a >= low) and np.all(a <= high)
  got = np.asarray(sac_stack.squashed_log_prob(mean, log_std, u, low, high))

  def inverse(a):  # action -> pre-squash u, in float64
    return np.arctanh(2.0 * (a - low) / (high - low) - 1.0)

  h = 1e-7 * (high - low)
  dudA = (inverse(a + h) - inverse(a - h)) / (2 * h)
  u64, std = inverse(a), np.exp(log_std.astype(np.float64))
  log_normal = -0.5 * ((u64 - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
  expected = np.sum(log_normal + np.log(np.abs(dudA)), axis=-1)
  np.testing.assert_allclose(got, expected, rtol=1e-4, atol=2e-3)
  # And the density integrates to one over the bounds (1-D, gas in [0, 1]).
  grid = np.linspace(1e-6, 1 - 1e-6, 200_001)
  ug = np.arctanh(2.0 * grid - 1.0)
  dens = np.exp(np.asarray(sac_stack.squashed_log_prob(
      jnp.full((grid.size, 1), 0.3), jnp.full((grid.size, 1), -0.4), jnp.asarray(ug[:, None], jnp.float32),
      (0.0,), (1.0,)), np.float64))
  assert abs(np.trapezoid(dens, grid) - 1.0) < 2e-3


def test_discrete_soft_value_and_target_match_a_hand_computation():
  logits = np.array([[0.0, 1.0, -1.0], [2.0, 0.0, 0.0]], np.float32)
  q1 = np.array([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]], np.float32)
  q2 = np.array([[1.5, 1.0, 2.0], [1.0, -2.0, 3.0]], np.float32)
  alpha, gamma = 0.2, 0.9
  rewards, terminated = np.array([1.0, -0.5], np.float32), np.array([0.0, 1.0], np.float32)
  expected_v = []
  for b in range(2):
    z = np.exp(logits[b] - logits[b].max())
    pi = z / z.sum()
    expected_v.append(sum(pi[a] * (min(q1[b, a], q2[b, a]) - alpha * np.log(pi[a])) for a in range(3)))
  v = sac_stack.discrete_soft_value(logits, q1, q2, alpha)
  np.testing.assert_allclose(v, expected_v, rtol=1e-5)
  y = sac_stack.td_target(rewards, terminated, v, gamma)
  np.testing.assert_allclose(y, [1.0 + 0.9 * expected_v[0], -0.5], rtol=1e-5)


def test_critic_target_of_the_network_matches_a_hand_computation():
  c, state = _sac_state("discrete")
  p, spec = state.params, state.params.spec
  batch = _transitions(np.random.default_rng(0), "discrete")
  _, (m, _) = sac_stack.critic_loss({"encoder": p.encoder, "critic": p.critic}, p, batch, jax.random.PRNGKey(0),
                                    c.loss.gamma, 0.5)
  f_next = np.asarray(sac_stack.features(spec, p.encoder, batch.next_obs))
  f_next_t = np.asarray(sac_stack.features(spec, p.target_encoder, batch.next_obs))
  logits = np.asarray(sac_stack.actor_out(spec, p.actor, f_next), np.float64)
  q1, q2 = (np.asarray(q, np.float64) for q in sac_stack.q_values(spec, p.target_critic, f_next_t))
  pi = np.exp(logits - logits.max(-1, keepdims=True))
  pi /= pi.sum(-1, keepdims=True)
  alpha = float(c.sac.init_alpha)
  v = np.sum(pi * (np.minimum(q1, q2) - alpha * np.log(pi)), axis=-1)
  y = 0.5 * batch.rewards + c.loss.gamma * (1 - batch.terminated) * v
  np.testing.assert_allclose(float(m["sac/target"]), y.mean(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_one_update_moves_the_targets_by_tau(kind):
  c, state = _sac_state(kind, tau=0.1)
  rng = np.random.default_rng(3)
  # Start the targets away from the online networks, so the Polyak step is visible.
  jiggle = lambda t: jax.tree_util.tree_map(lambda x: x + jnp.asarray(rng.normal(size=x.shape), x.dtype) * 0.1, t)
  state = state.replace(params=state.params.replace(target_encoder=jiggle(state.params.target_encoder),
                                                    target_critic=jiggle(state.params.target_critic)))
  old = jax.tree_util.tree_map(np.array, state.params)
  update = sac_stack.make_update(c)
  new, m = update(state, _transitions(rng, kind))
  assert int(m["nonfinite"]) == 0 and int(new.updates) == 1
  for target, online, before in ((new.params.target_encoder, new.params.encoder, old.target_encoder),
                                 (new.params.target_critic, new.params.critic, old.target_critic)):
    expect = jax.tree_util.tree_map(lambda o, t: 0.1 * o + 0.9 * t, online, before)
    chex.assert_trees_all_close(target, expect, rtol=1e-5, atol=1e-6)
  moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), new.params.encoder, old.encoder)
  assert max(jax.tree_util.tree_leaves(moved)) > 0  # the critic loss trains the encoder


@pytest.mark.parametrize("scale, direction", [(1.0, +1), (0.0, -1)])
def test_temperature_moves_towards_the_target_entropy(scale, direction):
  """Discrete: target log(n) is above any entropy (alpha must rise); target 0 is below (alpha must fall)."""
  c, state = _sac_state("discrete", target_entropy_scale=scale)
  before = float(state.params.log_alpha)
  new, m = sac_stack.make_update(c)(state, _transitions(np.random.default_rng(4), "discrete"))
  assert np.sign(float(new.params.log_alpha) - before) == direction
  # Continuous, at the loss: entropy below target -> d loss / d log_alpha < 0 (gradient descent raises alpha).
  g = jax.grad(sac_stack.alpha_loss)(jnp.float32(0.0), jnp.float32(-5.0), -3.0)
  assert float(g) < 0


def test_ppo_loss_gradients_reach_every_conv_layer():
  c = _config("ppo_stack")
  params = ppo_stack.init_params(jax.random.PRNGKey(0), ppo_stack.make_spec(STACK, DISCRETE, c))
  rng = np.random.default_rng(0)
  b = 16
  batch = losses.PPOBatch(
      rng.integers(0, 256, (b, *STACK)).astype(np.uint8), rng.integers(0, 3, b).astype(np.int32),
      np.full(b, -1.1, np.float32), rng.normal(size=b).astype(np.float32), rng.normal(size=b).astype(np.float32))
  grads, m = jax.grad(ppo_stack.stack_ppo_loss, has_aux=True)(params, batch, c.loss)
  assert np.isfinite(float(m["ppo/loss"]))
  enc = grads.encoder
  convs = [k for k in enc if k.startswith("ConvDown")]
  assert len(convs) == len(c.net.channels)
  for name in convs + ["Dense_0"]:
    assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree_util.tree_leaves(enc[name])), name


def test_ppo_stack_logp_is_under_the_noisy_behaviour_and_the_loss_matches_it():
  """Continuous ppo_stack: logp is N(loc, std^2 + noise^2)'s, and the loss given the noise has ratio 1."""
  c = _config("ppo_stack")
  params = ppo_stack.init_params(jax.random.PRNGKey(0), ppo_stack.make_spec(STACK, CONTINUOUS, c))
  rng = np.random.default_rng(0)
  b, noise = 16, 0.4
  stacks = rng.integers(0, 256, (b, *STACK)).astype(np.uint8)
  out = ppo_stack.act(params, stacks, jnp.float32(noise), jax.random.PRNGKey(1))
  dist = nets.policy(params, ppo_stack.features(params, stacks))
  chex.assert_trees_all_close(out.logp, nets.log_prob(dist, out.action, noise), atol=1e-5, rtol=1e-5)
  batch = losses.PPOBatch(stacks, out.action, out.logp, rng.normal(size=b).astype(np.float32),
                          rng.normal(size=b).astype(np.float32), np.full(b, noise, np.float32))
  _, m = ppo_stack.stack_ppo_loss(params, batch, c.loss)
  assert abs(float(m["ppo/approx_kl"])) < 1e-6 and float(m["ppo/clip_frac"]) == 0.0


def _ppo_stack_update_inputs(c, logp=None):
  """A fresh discrete ppo_stack state of `c` and a 4 x 4 rollout of random frames; logp default: uniform's."""
  state = ppo_stack.init_state(jax.random.PRNGKey(1),
                               ppo_stack.init_params(jax.random.PRNGKey(0), ppo_stack.make_spec(STACK, DISCRETE, c)), c)
  rng = np.random.default_rng(0)
  t, n = 4, 4
  ro = PPORollout(
      rng.integers(0, 256, (t, n, *STACK)).astype(np.uint8), rng.integers(0, 3, (t, n)).astype(np.int32),
      np.full((t, n), -np.log(3), np.float32) if logp is None else logp, np.zeros((t, n), np.float32),
      rng.normal(size=(t, n)).astype(np.float32), np.full((t, n), 0.99, np.float32), np.zeros(n, np.float32))
  return state, ro


def _max_change(after, before) -> float:
  return max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
      lambda a, b: float(np.abs(np.asarray(a) - b).max()), after, before)))


def test_ppo_update_is_one_jit_and_learns_a_fixed_batch():
  c = _config("ppo_stack")
  c.train.minibatch = 8
  state, ro = _ppo_stack_update_inputs(c)
  update = ppo_stack.make_update(c)
  enc0 = jax.tree_util.tree_map(np.array, state.params.encoder)
  state, m = update(state, ro)
  assert int(state.updates) == 1 and int(m["nonfinite"]) == 0
  assert _max_change(state.params.encoder, enc0) > 0


@pytest.mark.parametrize("target_kl", [0.0, 1e-6])
def test_ppo_stack_update_stops_early_at_its_target_kl(target_kl):
  """train.target_kl reaches ppo_stack's update: a rollout whose logp is not the policy's stops at once."""
  c = _config("ppo_stack")
  c.train.minibatch = 8
  c.train.target_kl = target_kl
  state, ro = _ppo_stack_update_inputs(c, np.random.default_rng(1).normal(-1.5, 0.5, (4, 4)).astype(np.float32))
  before = jax.tree_util.tree_map(np.array, state.params)
  state, m = ppo_stack.make_update(c)(state, ro)
  if target_kl:  # the first minibatch's KL is already above the bound
    assert float(m["ppo/kl_stop_frac"]) == 1.0 and _max_change(state.params, before) == 0.0
  else:
    assert "ppo/kl_stop_frac" not in m and _max_change(state.params, before) > 0


def test_ppo_stack_anneals_its_step_size_and_sac_stack_refuses_it():
  """optim.anneal_lr: ppo_stack's update after k updates equals a constant-lr update at lr * (1 - k / N)."""
  got = {}
  for name, anneal, scale in (("annealed", True, 1.0), ("at_fraction", False, None)):
    c = _config("ppo_stack")
    c.train.minibatch = 8
    n = schedules.rl_updates(c)
    k = n // 4
    c.optim.anneal_lr = anneal
    if scale is None:
      c.optim.lr = c.optim.lr * (1.0 - k / n)
    state, ro = _ppo_stack_update_inputs(c)
    before = jax.tree_util.tree_map(np.array, state.params)
    state, m = ppo_stack.make_update(c)(state.replace(updates=jnp.asarray(k, jnp.int32)), ro)
    assert int(m["nonfinite"]) == 0 and _max_change(state.params, before) > 0
    got[name] = (jax.tree_util.tree_map(np.array, state.params), float(m["ppo/lr"]))
  chex.assert_trees_all_close(got["annealed"][0], got["at_fraction"][0], atol=1e-7, rtol=1e-5)
  assert got["annealed"][1] == pytest.approx(got["at_fraction"][1], rel=1e-6)
  c = _config("sac_stack")
  c.optim.anneal_lr = True
  with pytest.raises(ValueError, match="anneal_lr"):
    config_lib.validate(c)


# ----------------------------------------------------------------------------- bad input


def test_stack_size_below_one_is_rejected():
  c = _config("ppo_stack")
  c.env.frame_stack = 0
  with pytest.raises(ValueError, match="frame_stack must be an integer >= 1"):
    config_lib.validate(c)
  with pytest.raises(ValueError, match=">= 1"):
    framestack.FrameStacker(2, FRAME, 0)
  with pytest.raises(ValueError, match=">= 1"):
    framestack.StackReplay(100, 2, FRAME, -1)
  lfa = small_config()
  lfa.env.frame_stack = 4
  with pytest.raises(ValueError, match="takes no frame stack"):
    config_lib.validate(lfa)
  lfa.env.frame_stack, lfa.algo = 1, "dreamer"
  with pytest.raises(ValueError, match="unknown algo"):
    config_lib.validate(lfa)


def _tiny(name, **over):
  c = presets.load_config_file(name)
  c.train.total_steps = 512
  c.eval.every = 512
  c.eval.episodes = 2
  c.log.checkpoint_every = 512
  for k, v in over.items():
    group, key = k.split(".")
    c[group][key] = v
  return c


def test_seeds_trained_in_pieces_merge_into_the_run_of_all_of_them(tmp_path, monkeypatch):
  """ppo_stack seeds 0 and 1 trained one at a time, packed params-only and merged, equal a lockstep run of both:
  the same params to the bit, the same logs, and the same final evaluation returns. A piece's final evaluation,
  made before the merge, is carried into the merged folder and not made again."""
  from lfa_jax.run import evaluate
  c = _tiny("smoke,ppo_stack")
  for name, seeds in (("both", [0, 1]), ("a", [0]), ("b", [1])):
    assert loop.train(agents.make_agent, c, str(tmp_path / name), seeds=seeds, progress=False)["stage"] == loop.DONE
  for name in ("both", "a", "b"):
    layout.pack(agents, tmp_path / name, tmp_path / f"{name}_final", params_only=True)
  piece_a = evaluate.evaluate_all_seeds(agents, tmp_path / "a_final", episodes=2)  # b is left for after the merge
  merged = tmp_path / "merged"
  summary = layout.merge(agents, [tmp_path / "a_final", tmp_path / "b_final"], merged)
  assert layout.read_seeds(merged) == [0, 1] and [p["seeds"] for p in summary["merged_from"]] == [[0], [1]]
  assert summary["wall_s"] == pytest.approx(sum(layout.read_summary(tmp_path / n)["wall_s"] for n in ("a", "b")))
  for index, seed in enumerate([0, 1]):
    _, want, _ = layout.load_params(agents, tmp_path / "both_final", index)
    _, got, _ = layout.load_params(agents, merged, index)
    chex.assert_trees_all_equal(jax.device_get(got), jax.device_get(want))
    strip = lambda rs: [{k: v for k, v in r.items() if not (k.endswith("_s") or k.startswith("time/"))} for r in rs]
    assert strip(layout.read_metrics(merged, seed)) == strip(layout.read_metrics(tmp_path / "both", seed))
  carried = json.loads(evaluate.final_eval_path(merged, "greedy", 2).read_text())
  assert (carried["complete"], carried["seeds"], carried["results"]) == (False, [0, 1], piece_a["results"])
  a = evaluate.evaluate_all_seeds(agents, tmp_path / "both_final", episodes=2)
  evaluated = []
  real = evaluate.evaluate_seed
  monkeypatch.setattr(evaluate, "evaluate_seed", lambda *args, **kw: evaluated.append(kw["seed_index"])
                      or real(*args, **kw))
  b = evaluate.evaluate_all_seeds(agents, merged, episodes=2)
  assert evaluated == [1] and b["complete"]  # seed 0's result came from its piece
  assert {s: r["returns"] for s, r in a["results"].items()} == {s: r["returns"] for s, r in b["results"].items()}
  assert b["mean"] == pytest.approx(a["mean"])
  evaluate.evaluate_all_seeds(agents, tmp_path / "b_final", episodes=2, max_steps=50)  # another step cap than a's
  with pytest.raises(ValueError, match="evaluated differently.*max_steps"):
    layout.merge(agents, [tmp_path / "a_final", tmp_path / "b_final"], tmp_path / "bad4")
  assert not (tmp_path / "bad4").exists()
  with pytest.raises(ValueError, match="disjoint seeds"):
    layout.merge(agents, [tmp_path / "a_final", tmp_path / "both_final"], tmp_path / "bad")
  with pytest.raises(ckpt_lib.CheckpointError, match="holds checkpoints"):
    layout.merge(agents, [tmp_path / "a_final", tmp_path / "b"], tmp_path / "bad2")
  other = tmp_path / "other_final"
  shutil.copytree(tmp_path / "b_final", other)
  config = json.loads((other / "config.json").read_text())
  config["loss"]["clip"] = 0.3
  (other / "config.json").write_text(json.dumps(config))
  with pytest.raises(ValueError, match="loss.clip"):
    layout.merge(agents, [tmp_path / "a_final", other], tmp_path / "bad3")


def test_a_checkpoint_loaded_as_another_algo_gives_a_clear_error(tmp_path):
  wd = tmp_path / "ppo"
  summary = loop.train(agents.make_agent, _tiny("smoke,ppo_stack"), str(wd), progress=False)
  assert summary["env_steps"] == 512 and json.loads((wd / "config.json").read_text())["algo"] == "ppo_stack"
  assert summary["algo"] == "ppo_stack" and summary["stage"] == loop.DONE
  config, params, _ = layout.load_params(agents, wd)
  assert config.algo == "ppo_stack" and params.spec.obs_shape == (32, 32, 4)
  before = sorted(p.name for p in (wd / "checkpoints").iterdir())
  with pytest.raises(ckpt_lib.CheckpointError, match="algo 'ppo_stack', but it is being loaded as 'sac_stack'"):
    loop.train(agents.make_agent, _tiny("smoke,sac_stack"), str(wd), progress=False)
  with pytest.raises(ckpt_lib.CheckpointError, match="loaded as 'lfa'"):
    export.load_agent(agents, wd)
  with pytest.raises(ckpt_lib.CheckpointError, match="loaded as 'lfa'"):
    loop.train(agents.make_agent, _tiny("smoke", **{"train.pretrain_steps": 256}), str(wd), progress=False)
  assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == before


def test_a_packed_baseline_resumes_only_if_it_keeps_no_replay(tmp_path, caplog):
  """bin/pack.py drops replays: ppo_stack keeps none, so its copy resumes with nothing lost; sac_stack's updates
  sample its replay from the first step, so its copy is refused."""
  ppo = _tiny("smoke,ppo_stack")
  loop.train(agents.make_agent, ppo, str(tmp_path / "ppo"), progress=False)
  layout.pack(agents, tmp_path / "ppo", tmp_path / "ppo_packed")
  ppo.train.total_steps = 1024
  with caplog.at_level("WARNING"):
    out = loop.train(agents.make_agent, ppo, str(tmp_path / "ppo_packed"), progress=False)
  assert out["env_steps"] == 1024 and out["stage"] == loop.DONE and "has no replay" not in caplog.text
  sac = _tiny("smoke,sac_stack", **{"train.total_steps": 256, "eval.every": 256, "eval.episodes": 1})
  loop.train(agents.make_agent, sac, str(tmp_path / "sac"), progress=False)
  layout.pack(agents, tmp_path / "sac", tmp_path / "sac_packed")
  sac.train.total_steps = 512
  with pytest.raises(ckpt_lib.CheckpointError, match="has no replay.*'train' cannot continue"):
    loop.train(agents.make_agent, sac, str(tmp_path / "sac_packed"), progress=False)
  assert loop.train(agents.make_agent, sac, str(tmp_path / "sac"), progress=False)["env_steps"] == 512  # the original resumes


@pytest.mark.parametrize("algo, other", [("lfa", "smoke,ppo_stack"), ("ppo_stack", "smoke"),
                                         ("sac_stack", "smoke,ppo_stack")])
def test_each_agent_trains_its_own_algo_only(algo, other):
  """The loop picks the agent by config.algo (`agents.make_agent`); an agent given another algo's config refuses it
  (as the LFA trainer refused a frame-stack baseline's config)."""
  with pytest.raises(ValueError, match=f"trains algo .{algo}."):
    agent = agents.agent_class(algo)(_tiny(other), [0], "loop")
    agent.close()


# ----------------------------------------------------------------------------- learning


def _late_eval(wd):
  return [r["eval/return_mean"] for r in layout.read_metrics(wd) if "eval/return_mean" in r]


@pytest.mark.slow
def test_sac_stack_learns_the_toy_motion_task_and_resumes(tmp_path):
  """4 frames reveal the square's heading; one frame cannot (random 16, best single frame ~16.2, optimum 31.5)."""
  c = _tiny("smoke,sac_stack", **{"train.total_steps": 1280, "eval.every": 1280, "log.checkpoint_every": 640})
  summary = loop.train(agents.make_agent, c, str(tmp_path / "sac"), progress=False)
  print("sac_stack toy:", summary)
  assert summary["env_steps"] == 1280
  assert summary["last_eval"][str(c.seed)] > toy.single_frame_return(32, 32) + 8.0
  # Resuming with a larger budget continues from the checkpoint, replay included.
  c.train.total_steps = 1536
  again = loop.Loop(agents.make_agent, c, str(tmp_path / "sac"), progress=False)
  assert again.env_steps == 1280 and len(again.agent.replays[0]) > 1000
  more = again.run()
  assert more["env_steps"] == 1536 and more["stage"] == loop.DONE
  assert max(r["step"] for r in layout.read_metrics(tmp_path / "sac") if "sac/critic_loss" in r) == 1536


@pytest.mark.slow
def test_ppo_stack_learns_the_toy_motion_task(tmp_path):
  c = _tiny("smoke,ppo_stack", **{"train.total_steps": 8192, "eval.every": 8192, "log.checkpoint_every": 8192,
                                  "eval.episodes": 8})
  summary = loop.train(agents.make_agent, c, str(tmp_path / "ppo"), progress=False)
  print("ppo_stack toy:", summary)
  assert summary["env_steps"] == 8192
  assert summary["last_eval"][str(c.seed)] > toy.single_frame_return(32, 32) + 6.0


def _first_rollout(c, patch=None) -> PPORollout:
  """The rollout the first update of a one-seed ppo_stack agent learns from (its stage's first step).

  `patch(agent)` may change the agent (its envs) before that step.
  """
  agent = agents.make_agent(c, [c.seed], "loop")
  try:
    state = agent.init_state()
    if patch is not None:
      patch(agent)
    update, seen = agent.steps.update, []

    def recording(states, rollouts, active=None):
      seen.append(jax.device_get(rollouts))
      return update(states, rollouts, active=active)
    agent.steps.update = recording
    (stage,) = agent.stages()
    stage.step(state, 0)
  finally:
    agent.close()
  assert len(seen) == 1
  return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], seen[0])  # seed 0 of the stacked rollouts


def test_ppo_rollout_cuts_and_bootstraps_at_truncations_and_restarts_the_stack():
  """Toy episodes truncate every 32 steps in all envs at once: discounts 0 there, a value bootstrap in the
  reward, and the next stack holds only the new episode's first frame."""
  c = _tiny("smoke,ppo_stack")
  ro = _first_rollout(c)
  t_len, n = c.train.rollout_len, c.train.num_envs
  chex.assert_shape(ro.x, (t_len, n, 32, 32, K))
  ends = np.arange(t_len) % 32 == 31
  np.testing.assert_array_equal(ro.discounts[ends], 0.0)
  np.testing.assert_allclose(ro.discounts[~ends], c.loss.gamma)
  raw = ro.rewards[ends]
  assert np.all(np.abs(raw - np.round(raw)) > 1e-6)  # {0, 1} plus gamma * V(final stack)
  np.testing.assert_array_equal(ro.rewards[~ends], np.round(ro.rewards[~ends]))  # the toy's own 0 / 1
  for t in np.flatnonzero(ends)[:-1] + 1:  # first step of the next episode: four copies of one frame
    frames = ro.x[t]
    for j in range(1, K):
      np.testing.assert_array_equal(frames[..., j], frames[..., 0])
  assert not all(np.array_equal(ro.x[5][..., j], ro.x[5][..., 0]) for j in range(1, K))


def test_a_baseline_of_several_seeds_is_one_workdir_that_resumes(tmp_path):
  """Two sac_stack seeds train in one workdir of the one layout (`lfa_jax.run.layout`): one stacked checkpoint,
  each seed's config and log under seed_<s>/; it resumes, and other seeds or another algo are refused."""
  from lfa_jax.run import evaluate as evaluate_lib
  c = _tiny("smoke,sac_stack", **{"train.total_steps": 256, "eval.every": 256, "eval.episodes": 1})
  out = loop.train(agents.make_agent, c, str(tmp_path), seeds=[0, 42], progress=False)
  assert out["env_steps"] == 256 and out["seeds"] == [0, 42] and not out["stopped"]
  assert sorted(out["last_eval"]) == ["0", "42"] and out["seed_exec"] == "loop"
  for s in (0, 42):
    saved = json.loads((tmp_path / f"seed_{s}" / "config.json").read_text())
    assert saved["seed"] == s and saved["algo"] == "sac_stack"
    assert any("eval/return_mean" in r for r in layout.read_metrics(tmp_path, seed=s))
  # The folder layout bin/report.py reads, as for an LFA variant.
  assert json.loads((tmp_path / "seeds.json").read_text()) == {"seeds": [0, 42]}
  assert json.loads((tmp_path / "summary.json").read_text())["total_steps"] == 256
  assert json.loads((tmp_path / "config.json").read_text())["algo"] == "sac_stack"
  # One stacked checkpoint at the top, no per-seed workdirs.
  assert (tmp_path / "checkpoints").is_dir() and not list(tmp_path.glob("seed_*/checkpoints"))
  assert c.seed == 0  # the caller's config is not mutated
  # Each seed evaluates from the one workdir.
  for i, s in enumerate((0, 42)):
    config, _, source = layout.load_params(agents, tmp_path, i)
    assert config.seed == s and f"seed {s}" in source
  ev = evaluate_lib.evaluate_seed(agents, tmp_path, seeds=[5], seed_index=1)
  assert ev["algo"] == "sac_stack" and len(ev["returns"]) == 1 and "seed 42" in ev["source"]
  # Running again resumes: finished seeds train no further.
  again = loop.train(agents.make_agent, c, str(tmp_path), seeds=[0, 42], progress=False)
  assert again["env_steps"] == 256 and again["last_eval"] == out["last_eval"]
  with pytest.raises(ckpt_lib.CheckpointError, match="holds seeds"):
    loop.train(agents.make_agent, c, str(tmp_path), seeds=[0, 7], progress=False)
  with pytest.raises(ckpt_lib.CheckpointError, match="loaded as 'lfa'"):
    loop.train(agents.make_agent, _tiny("smoke", **{"train.pretrain_steps": 256}), str(tmp_path), seeds=[0, 42], progress=False)


@pytest.mark.parametrize("algo", ["ppo_stack", "sac_stack"])
def test_baseline_config_keeps_the_experiment_and_drops_stage_1(algo):
  lfa = presets.load_config_file("takecover,cpu")
  c = config_lib.baseline_config(lfa, algo)
  assert (c.algo, c.env.frame_stack, c.train.pretrain_steps, c.train.pretrain_epochs) == (algo, 4, 0, 0)
  for key in ("env_name", "seed"):
    assert c[key] == lfa[key]
  for group in ("eval", "sac"):
    assert c[group].to_dict() == lfa[group].to_dict()
  # The same optimiser; Stage 1's step-size scale (2 in the cpu budget) goes back to 1 with Stage 1,
  # and its annealing is off; the predictor's scale (3) goes back to 1 with the predictor. PPO's
  # annealing (on in the cpu budget) stays for ppo_stack; SAC has no PPO updates to anneal.
  assert lfa.optim.pretrain_lr_scale == 2.0 and c.optim.pretrain_lr_scale == 1.0
  assert lfa.optim.pretrain_anneal_lr and not c.optim.pretrain_anneal_lr
  assert lfa.optim.pred_lr_scale == 3.0 and c.optim.pred_lr_scale == 1.0
  assert lfa.optim.anneal_lr and c.optim.anneal_lr == (algo == "ppo_stack")
  assert dict(c.optim.to_dict(), pretrain_lr_scale=2.0, pretrain_anneal_lr=True, pred_lr_scale=3.0,
              anneal_lr=True) == lfa.optim.to_dict()
  assert c.train.total_steps == lfa.train.total_steps and c.net.compute_dtype == "auto"
  assert (lfa.algo, lfa.env.frame_stack) == ("lfa", 1)  # a copy: the LFA config is unchanged
  # The baseline presets are this function of the LFA ones.
  for env in ("takecover", "carracing", "defendline"):
    for suffix in ("", ",cpu"):
      assert (presets.load_config_file(f"{env},{algo}{suffix}").to_dict()
              == config_lib.baseline_config(presets.load_config_file(f"{env}{suffix}"), algo).to_dict())
  with pytest.raises(ValueError, match="not a frame-stack baseline"):
    config_lib.baseline_config(lfa, "dreamer")


# ----------------------------------------------------------------------------- seeds in lockstep

LOCKSTEP_SEEDS = (0, 42)
UNTIMED = ("time/", "wall_s", "steps_per_s")


def _lockstep_config(algo, seed=42):
  over = {"ppo_stack": {"train.total_steps": 512, "train.rollout_len": 32, "train.ppo_epochs": 2},
          "sac_stack": {"train.total_steps": 256, "train.rollout_len": 8, "sac.learning_starts": 128,
                        "sac.update_every": 16, "sac.batch": 16}}[algo]
  c = _tiny(f"smoke,{algo}", **{"eval.every": 256, "eval.episodes": 1, "net.channels": (8, 16), "net.hidden": 32,
                                **over})
  c.seed = seed
  return c


def _leaves(tree):
  return jax.tree_util.tree_leaves(jax.device_get(tree))


@pytest.fixture(scope="module")
def lockstep_alone(tmp_path_factory):
  """Per algo, seed 42 trained alone (S = 1, the single-seed jit): its params and untimed metrics."""
  out = {}

  def get(algo):
    if algo not in out:
      wd = tmp_path_factory.mktemp(f"alone_{algo}")
      loop.train(agents.make_agent, _lockstep_config(algo), str(wd), progress=False, seed_exec="loop")
      _, params, _ = layout.load_params(agents, wd)
      out[algo] = (params, [{k: v for k, v in r.items() if not k.startswith(UNTIMED)}
                            for r in layout.read_metrics(wd)])
    return out[algo]
  return get


@pytest.mark.parametrize("seed_exec", ["vmap", pytest.param("map", marks=pytest.mark.slow),
                                       pytest.param("loop", marks=pytest.mark.slow)])
@pytest.mark.parametrize("algo", ["ppo_stack", "sac_stack"])
def test_a_seed_trained_in_lockstep_equals_it_alone(tmp_path, lockstep_alone, algo, seed_exec):
  """A seed axis gives each seed the run it has alone, up to float rounding, for each seed_exec."""
  want_params, want_metrics = lockstep_alone(algo)
  folder = tmp_path / seed_exec
  out = loop.train(agents.make_agent, _lockstep_config(algo, seed=0), str(folder), seeds=LOCKSTEP_SEEDS, progress=False,
                   seed_exec=seed_exec)
  assert out["seed_exec"] == seed_exec and out["env_steps"] == _lockstep_config(algo).train.total_steps
  config, got_params, _ = layout.load_params(agents, folder, LOCKSTEP_SEEDS.index(42))
  assert config.seed == 42
  for a, b in zip(_leaves(got_params), _leaves(want_params), strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=f"{algo} {seed_exec}")
  got_metrics = [{k: v for k, v in r.items() if not k.startswith(UNTIMED)}
                 for r in layout.read_metrics(folder, seed=42)]
  assert [sorted(r) for r in got_metrics] == [sorted(r) for r in want_metrics]
  for g, w in zip(got_metrics, want_metrics):
    for k in w:
      np.testing.assert_allclose(g[k], w[k], rtol=1e-4, atol=1e-5, err_msg=f"{algo} {seed_exec} {k}")
  # Seed 0 is another run, not a copy of seed 42.
  _, other, _ = layout.load_params(agents, folder, LOCKSTEP_SEEDS.index(0))
  assert not all(np.array_equal(a, b) for a, b in zip(_leaves(other.encoder), _leaves(got_params.encoder)))
  if seed_exec == "vmap":
    # A lockstep folder resumes with a loop, and a finished seed trains no further.
    again = loop.train(agents.make_agent, _lockstep_config(algo, seed=0), str(folder), seeds=LOCKSTEP_SEEDS, progress=False,
                       seed_exec="loop")
    assert again["env_steps"] == out["env_steps"] and again["seed_exec"] == "loop"


@pytest.mark.parametrize("seed_exec", seeds_lib.SEED_EXECS)
def test_a_lockstep_update_matches_per_seed_updates(seed_exec):
  """One sac_stack update over the seed axis of two states (`agents.stack.StackSteps`) equals each state's own update."""
  rng = np.random.default_rng(0)
  c, s0 = _sac_state("discrete")
  s1 = s0.replace(key=jax.random.PRNGKey(7))  # another seed's learner key
  b0, b1 = _transitions(rng, "discrete"), _transitions(rng, "discrete")
  cfg = frozen.freeze_config(c)
  single = jax.jit(lambda s, b: sac_stack.update_step(s, b, cfg), donate_argnums=0)  # one seed's own update
  want = [single(jax.tree_util.tree_map(jnp.copy, s), b) for s, b in ((s0, b0), (s1, b1))]
  steps = stack.StackSteps(2, seed_exec, sac_stack.update_step, c)
  assert steps.seed_exec == seed_exec
  states, metrics_ = steps.update(seeds_lib.stack([s0, s1]), seeds_lib.np_stack([b0, b1]))
  chex.assert_tree_shape_prefix(states.params.encoder, (2,))
  for i in range(2):
    for a, b in zip(_leaves(seeds_lib.index(states, i)), _leaves(want[i][0]), strict=True):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=f"{seed_exec} seed {i}")
    np.testing.assert_allclose(metrics_["sac/critic_loss"][i], want[i][1]["sac/critic_loss"], rtol=1e-4)
  with pytest.raises(ValueError, match="seed_exec"):
    stack.StackSteps(2, "pmap", sac_stack.update_step, c)


def test_ppo_stack_masks_a_crashed_step_out_of_its_update():
  """A step lost to an env crash gets advantage 0 (reward = its own value, discount 0) and mask 0."""
  c = _tiny("smoke,ppo_stack", **{"train.rollout_len": 8})

  def crash_one_step(agent):
    vec = agent.runs[0].vec
    step, calls = vec.step, [0]

    def crashing(actions):
      res = step(actions)
      calls[0] += 1
      if calls[0] == 3:  # step t = 2 of env 0 is lost, as VectorEnv reports a dead worker
        crashed = res.crashed.copy()
        crashed[0] = True
        res = res._replace(crashed=crashed, reward=np.where(crashed, 0.0, res.reward),
                           terminated=res.terminated & ~crashed, truncated=res.truncated & ~crashed)
      return res
    vec.step = crashing
  ro = _first_rollout(c, crash_one_step)
  assert ro.mask[2, 0] == 0 and ro.mask.sum() == ro.mask.size - 1
  assert ro.discounts[2, 0] == 0 and ro.rewards[2, 0] == ro.values[2, 0]


@pytest.mark.parametrize("seeds", [None, [0, 42]])
@pytest.mark.parametrize("algo", ["ppo_stack", "sac_stack"])
def test_a_failed_baseline_start_leaves_the_workdir_untouched(tmp_path, algo, seeds):
  c = _tiny(f"smoke,{algo}")
  c.env_name = "no_such_env"
  with pytest.raises(ValueError, match="unknown environment"):
    loop.train(agents.make_agent, c, str(tmp_path / "run"), seeds=seeds, progress=False)
  assert not (tmp_path / "run").exists()
