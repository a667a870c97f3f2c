"""Tests for lfa_jax.nets.networks: shapes, dtypes, parameter counts, distributions, bad input.

Forward checks run on the small config from conftest (16x16 observations).
The full 96x96 networks are only traced (`jax.eval_shape`, no compile) for
parameter counts and layer shapes, and jitted once per channel count for the
encode/decode round trip.
"""

import dataclasses
import functools

import chex
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from lfa_jax import config as config_lib
from lfa_jax import presets
from lfa_jax.nets import networks as nets

B = 4

# The paper's two observation kinds: ViZDoom (grayscale, 2 actions without the
# no-op) and CarRacing (RGB, continuous steer / gas / brake).
FULL = {
    1: ((96, 96, 1), nets.ActionSpec("discrete", 2)),
    3: ((96, 96, 3), nets.ActionSpec("continuous", 3, (-1.0, 0.0, 0.0), (1.0, 1.0, 1.0))),
}


def full_shapes(channels: int, variant: str = "joint", **net_overrides) -> nets.Params:
  """Full-size params as ShapeDtypeStructs: `init` traced, nothing compiled or run."""
  cfg = config_lib.default_config()
  cfg.variant = variant
  for key, value in net_overrides.items():
    cfg.net[key] = value
  obs_shape, action = FULL[channels]
  return jax.eval_shape(lambda key: nets.init(key, obs_shape, action, cfg), jax.random.PRNGKey(0))


def random_like(shapes, seed: int = 0):
  """Concrete params of the given shapes filled from numpy (avoids compiling the full-size init)."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(lambda s: jnp.asarray(0.02 * rng.standard_normal(s.shape), s.dtype), shapes)


# ----------------------------------------------------------------------------- init


def test_init_param_tree(small_params):
  d, a, h = 8, 3, 32
  expected = {
      "encoder": {"ConvDown_0": {"kernel": (4, 4, 1, 8), "bias": (8,)},
                  "ConvDown_1": {"kernel": (4, 4, 8, 16), "bias": (16,)},
                  "Dense_0": {"kernel": (4 * 4 * 16, 2 * d), "bias": (2 * d,)}},
      "decoder": {"Dense_0": {"kernel": (d, 4 * 4 * 16), "bias": (4 * 4 * 16,)},
                  "ConvUp_0": {"kernel": (4, 4, 16, 8), "bias": (8,)},
                  "ConvUp_1": {"kernel": (4, 4, 8, 1), "bias": (1,)}},
      "predictor": {"Dense_0": {"kernel": (d + a, h), "bias": (h,)},
                    "Dense_1": {"kernel": (h, h), "bias": (h,)},
                    "Dense_2": {"kernel": (h, d), "bias": (d,)}},
      "actor": {"MLP_0": {"Dense_0": {"kernel": (2 * d, h), "bias": (h,)},
                          "Dense_1": {"kernel": (h, h), "bias": (h,)},
                          "Dense_2": {"kernel": (h, a), "bias": (a,)}}},
      "critic": {"Dense_0": {"kernel": (2 * d, h), "bias": (h,)},
                 "Dense_1": {"kernel": (h, h), "bias": (h,)},
                 "Dense_2": {"kernel": (h, 1), "bias": (1,)}},
      "q": {"Dense_0": {"kernel": (2 * d + a, h), "bias": (h,)},
            "Dense_1": {"kernel": (h, h), "bias": (h,)},
            "Dense_2": {"kernel": (h, 1), "bias": (1,)}},
  }
  params = small_params["discrete"]
  for name, shapes in expected.items():
    got = jax.tree_util.tree_map(jnp.shape, getattr(params, name))
    assert got == shapes, name
  for leaf in jax.tree_util.tree_leaves(params):
    assert leaf.dtype == jnp.float32
  assert params.spec.obs_shape == (16, 16, 1) and params.spec.policy_input_dim == 2 * d
  # Continuous actions add the state-independent log-std, initialised from the config.
  log_std = small_params["continuous"].actor["log_std"]
  chex.assert_shape(log_std, (2,))
  np.testing.assert_array_equal(log_std, np.full(2, -0.5, np.float32))


def test_init_optional_components(action_specs, make_config, small_obs_shape):
  cfg = make_config()
  cfg.variant = "nodp"
  shapes = jax.eval_shape(lambda k: nets.init(k, small_obs_shape, action_specs["discrete"], cfg),
                          jax.random.PRNGKey(0))
  assert shapes.predictor is None and shapes.q is None  # no predictor for NoDP; Q head off by default
  assert shapes.spec.policy_input_dim == 8
  chex.assert_shape(shapes.actor["MLP_0"]["Dense_0"]["kernel"], (8, 32))


def test_init_is_deterministic_in_the_key(action_specs, make_config, small_obs_shape):
  cfg = make_config()
  init = functools.partial(nets.init, obs_shape=small_obs_shape, action_spec=action_specs["discrete"], config=cfg)
  a, b, c = init(jax.random.PRNGKey(0)), init(jax.random.PRNGKey(0)), init(jax.random.PRNGKey(1))
  chex.assert_trees_all_equal(a, b)
  assert not np.array_equal(a.encoder["Dense_0"]["kernel"], c.encoder["Dense_0"]["kernel"])


# ----------------------------------------------------------------------------- encoder / decoder


def test_encode_uint8_and_float_agree(small_params, batches):
  params = small_params["discrete"]
  obs = batches.obs(B)
  mu, logvar = nets.encode(params, obs)
  chex.assert_shape([mu, logvar], (B, 8))
  chex.assert_type([mu, logvar], jnp.float32)
  chex.assert_tree_all_finite((mu, logvar))
  mu_f, logvar_f = nets.encode(params, obs.astype(np.float32) / 255.0)
  chex.assert_trees_all_close((mu, logvar), (mu_f, logvar_f), atol=1e-6, rtol=1e-6)


def test_decode_range_and_shape(small_params, batches):
  params = small_params["discrete"]
  z = 3.0 * batches.normal(B, 8)
  logits = nets.decode_logits(params, z)
  image = nets.decode(params, z)
  chex.assert_shape([logits, image], (B, 16, 16, 1))
  chex.assert_type([logits, image], jnp.float32)
  assert float(jnp.min(image)) >= 0.0 and float(jnp.max(image)) <= 1.0
  chex.assert_trees_all_close(image, jax.nn.sigmoid(logits))


@pytest.mark.parametrize("channels", [1, 3])
def test_full_size_layer_shapes(channels):
  """96 -> 48 -> 24 -> 12 -> 6 in the encoder and back to 96 in the decoder (traced, not compiled)."""
  shapes = full_shapes(channels)
  encoder, decoder = nets.modules(shapes.spec)["encoder"], nets.modules(shapes.spec)["decoder"]
  obs = jax.ShapeDtypeStruct((2, 96, 96, channels), jnp.float32)
  z = jax.ShapeDtypeStruct((2, 32), jnp.float32)
  _, enc_inter = jax.eval_shape(
      lambda p, o: encoder.apply({"params": p}, o, capture_intermediates=True), shapes.encoder, obs)
  _, dec_inter = jax.eval_shape(
      lambda p, z: decoder.apply({"params": p}, z, capture_intermediates=True), shapes.decoder, z)
  enc_sides = [enc_inter["intermediates"][f"ConvDown_{i}"]["__call__"][0].shape for i in range(4)]
  dec_sides = [dec_inter["intermediates"][f"ConvUp_{i}"]["__call__"][0].shape for i in range(4)]
  assert enc_sides == [(2, 48, 48, 32), (2, 24, 24, 64), (2, 12, 12, 128), (2, 6, 6, 256)]
  assert dec_sides == [(2, 12, 12, 128), (2, 24, 24, 64), (2, 48, 48, 32), (2, 96, 96, channels)]
  chex.assert_shape(shapes.encoder["Dense_0"]["kernel"], (6 * 6 * 256, 2 * 32))
  chex.assert_shape(shapes.decoder["Dense_0"]["kernel"], (32, 6 * 6 * 256))


@pytest.mark.parametrize("channels,compute_dtype", [(1, "float32"), (3, "bfloat16")])
def test_full_size_round_trip_jitted(channels, compute_dtype):
  """The full-size networks (matmul convs), jitted, batch 2; outputs are float32 in either compute dtype."""
  params = random_like(full_shapes(channels, compute_dtype=compute_dtype))
  obs = np.random.default_rng(channels).integers(0, 256, (2, 96, 96, channels)).astype(np.uint8)

  @jax.jit
  def round_trip(params, obs):
    mu, logvar = nets.encode(params, obs)
    return mu, logvar, nets.decode(params, mu)

  mu, logvar, image = round_trip(params, obs)
  chex.assert_shape([mu, logvar], (2, 32))
  chex.assert_shape(image, (2, 96, 96, channels))
  chex.assert_type([mu, logvar, image], jnp.float32)
  chex.assert_tree_all_finite((mu, logvar, image))
  assert float(jnp.min(image)) >= 0.0 and float(jnp.max(image)) <= 1.0


# ----------------------------------------------------------------------------- parameter counts


def conv(cin: int, cout: int) -> int:
  return 4 * 4 * cin * cout + cout  # 4x4 kernel + bias


def dense(fan_in: int, fan_out: int) -> int:
  return fan_in * fan_out + fan_out


def test_param_counts_full_config():
  """Exact counts at the paper's sizes, by hand from the layer list (D = 32, hidden 256)."""
  # C = 1 (ViZDoom, 2 actions) and C = 3 (CarRacing, 3 continuous actions).
  expected = {
      1: {
          "encoder": conv(1, 32) + conv(32, 64) + conv(64, 128) + conv(128, 256) + dense(6 * 6 * 256, 2 * 32),
          "decoder": dense(32, 6 * 6 * 256) + conv(256, 128) + conv(128, 64) + conv(64, 32) + conv(32, 1),
          "predictor": dense(32 + 2, 256) + dense(256, 256) + dense(256, 32),
          "actor": dense(64, 256) + dense(256, 256) + dense(256, 2),
          "critic": dense(64, 256) + dense(256, 256) + dense(256, 1),
          "q": dense(64 + 2, 256) + dense(256, 256) + dense(256, 1),
      },
      3: {
          "encoder": conv(3, 32) + conv(32, 64) + conv(64, 128) + conv(128, 256) + dense(6 * 6 * 256, 2 * 32),
          "decoder": dense(32, 6 * 6 * 256) + conv(256, 128) + conv(128, 64) + conv(64, 32) + conv(32, 3),
          "predictor": dense(32 + 3, 256) + dense(256, 256) + dense(256, 32),
          "actor": dense(64, 256) + dense(256, 256) + dense(256, 3) + 3,  # + log-std
          "critic": dense(64, 256) + dense(256, 256) + dense(256, 1),
          "q": dense(64 + 3, 256) + dense(256, 256) + dense(256, 1),
      },
  }
  # The same numbers written out, so a slip in the helpers above cannot hide.
  assert expected[1] == {"encoder": 1_279_008, "decoder": 992_993, "predictor": 82_976, "actor": 82_946,
                         "critic": 82_689, "q": 83_201}
  assert expected[3] == {"encoder": 1_280_032, "decoder": 994_019, "predictor": 83_232, "actor": 83_206,
                         "critic": 82_689, "q": 83_457}
  print("\ncomponent   C=1 (2 actions)   C=3 (3 continuous)")
  for channels in (1, 3):
    counts = nets.param_counts(full_shapes(channels, q_head=True))
    default_counts = nets.param_counts(full_shapes(channels, q_head=False))
    for name, value in expected[channels].items():
      assert counts[name] == value, (channels, name)
    assert default_counts["q"] == 0
    assert default_counts["total"] == sum(v for k, v in expected[channels].items() if k != "q")
    assert counts["total"] == sum(expected[channels].values())
  for name in expected[1]:
    print(f"{name:10s} {expected[1][name]:>16,d} {expected[3][name]:>20,d}")
  print(f"{'total':10s} {sum(v for k, v in expected[1].items() if k != 'q'):>16,d} "
        f"{sum(v for k, v in expected[3].items() if k != 'q'):>20,d}  (without q)")


def test_param_counts_nodp():
  """NoDP feeds x = mu (D inputs, not 2D) to the actor and critic and has no predictor."""
  counts = {channels: nets.param_counts(full_shapes(channels, variant="nodp")) for channels in (1, 3)}
  assert counts[1]["predictor"] == counts[3]["predictor"] == 0
  assert counts[1]["actor"] == dense(32, 256) + dense(256, 256) + dense(256, 2) == 74_754
  assert counts[3]["actor"] == dense(32, 256) + dense(256, 256) + dense(256, 3) + 3 == 75_014
  assert counts[1]["critic"] == counts[3]["critic"] == dense(32, 256) + dense(256, 256) + dense(256, 1) == 74_497


# ----------------------------------------------------------------------------- predictor, policy, values


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_predict_shapes(small_params, batches, action_specs, kind):
  params = small_params[kind]
  z = batches.normal(B, 8)
  action = batches.actions(action_specs[kind], (B,))
  zhat = nets.predict(params, z, action)
  chex.assert_shape(zhat, (B, 8))
  chex.assert_type(zhat, jnp.float32)
  vec = nets.action_vector(action, params.spec)
  chex.assert_shape(vec, (B, 3) if kind == "discrete" else (B, 2))
  if kind == "discrete":
    np.testing.assert_array_equal(vec, np.eye(3, dtype=np.float32)[action])
  bad = action[:, None] if kind == "discrete" else action[:, :1]
  with pytest.raises(ValueError, match="actions must have shape"):
    nets.predict(params, z, bad)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_policy_functions_shapes(small_params, batches, kind):
  params = small_params[kind]
  x = batches.normal(B, 16)
  dist = nets.policy(params, x)
  action = nets.sample(dist, jax.random.PRNGKey(0))
  greedy = nets.mode(dist)
  if kind == "discrete":
    chex.assert_shape(dist.loc, (B, 3))
    chex.assert_shape([action, greedy], (B,))
    chex.assert_type([action, greedy], jnp.int32)
    assert np.all((np.asarray(action) >= 0) & (np.asarray(action) < 3))
    np.testing.assert_array_equal(greedy, np.argmax(dist.loc, axis=-1))
  else:
    chex.assert_shape([dist.loc, action, greedy], (B, 2))
    chex.assert_shape(dist.log_std, (2,))
    chex.assert_type([action, greedy], jnp.float32)
    np.testing.assert_array_equal(greedy, dist.loc)
  logp, ent = nets.log_prob(dist, action), nets.entropy(dist)
  chex.assert_shape([logp, ent], (B,))
  chex.assert_type([logp, ent], jnp.float32)
  chex.assert_tree_all_finite((dist, action, logp, ent))
  v, q = nets.value(params, x), nets.q_value(params, x, action)
  chex.assert_shape([v, q], (B,))
  chex.assert_type([v, q], jnp.float32)


def test_q_value_needs_the_head(action_specs, make_config, small_obs_shape, batches):
  params = nets.init(jax.random.PRNGKey(0), small_obs_shape, action_specs["discrete"], make_config())
  assert params.q is None
  with pytest.raises(ValueError, match="q_head"):
    nets.q_value(params, batches.normal(B, 16), np.zeros(B, np.int32))


def test_policy_input(small_params):
  mu, zhat = jnp.ones((B, 8)), jnp.zeros((B, 8))
  x = nets.policy_input(small_params["discrete"].spec, mu, zhat)
  chex.assert_shape(x, (B, 16))
  np.testing.assert_array_equal(x[:, :8], mu)
  nodp = dataclasses.replace(small_params["discrete"].spec, use_predictor=False)
  chex.assert_shape(nets.policy_input(nodp, mu, zhat), (B, 8))


# ----------------------------------------------------------------------------- distributions against references


def test_gaussian_log_prob_and_entropy_reference():
  rng = np.random.default_rng(1)
  loc = rng.normal(size=(5, 3)).astype(np.float32)
  log_std = np.array([-1.0, 0.0, 0.7], np.float32)
  action = rng.normal(size=(5, 3)).astype(np.float32)
  dist = nets.PolicyDist(jnp.asarray(loc), jnp.asarray(log_std), discrete=False)
  ref_logp = stats.norm.logpdf(action, loc=loc, scale=np.exp(log_std)).sum(-1)
  ref_ent = stats.norm.entropy(scale=np.exp(log_std)).sum() * np.ones(5)
  np.testing.assert_allclose(nets.log_prob(dist, action), ref_logp, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(nets.entropy(dist), ref_ent, rtol=1e-5, atol=1e-5)


def test_categorical_log_prob_and_entropy_reference():
  rng = np.random.default_rng(2)
  logits = (3.0 * rng.normal(size=(6, 4))).astype(np.float32)
  action = rng.integers(0, 4, 6).astype(np.int32)
  dist = nets.PolicyDist(jnp.asarray(logits), jnp.zeros((), jnp.float32), discrete=True)
  log_p = special.log_softmax(logits.astype(np.float64), axis=-1)
  np.testing.assert_allclose(nets.log_prob(dist, action), log_p[np.arange(6), action], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(nets.entropy(dist), stats.entropy(np.exp(log_p), axis=-1), rtol=1e-5, atol=1e-5)


def test_samples_follow_the_distribution():
  n = 20_000
  gauss = nets.PolicyDist(jnp.broadcast_to(jnp.array([0.5, -1.0]), (n, 2)), jnp.array([-1.0, 0.3]), False)
  a = np.asarray(nets.sample(gauss, jax.random.PRNGKey(0)))
  std = np.exp([-1.0, 0.3])
  assert np.all(np.abs(a.mean(0) - [0.5, -1.0]) < 5 * std / np.sqrt(n))
  np.testing.assert_allclose(a.std(0), std, rtol=0.03)
  logits = np.log(np.array([0.1, 0.6, 0.3], np.float32))
  cat = nets.PolicyDist(jnp.broadcast_to(jnp.asarray(logits), (n, 3)), jnp.zeros(()), True)
  freq = np.bincount(np.asarray(nets.sample(cat, jax.random.PRNGKey(1))), minlength=3) / n
  np.testing.assert_allclose(freq, [0.1, 0.6, 0.3], atol=5 * np.sqrt(0.25 / n))


# ----------------------------------------------------------------------------- bad input


def test_encode_rejects_wrong_observation_shape(small_params, batches):
  with pytest.raises(ValueError, match=r"\[B, 16, 16, 1\]"):
    nets.encode(small_params["discrete"], batches.obs(2, (16, 16, 3)))
  with pytest.raises(ValueError, match=r"\[B, 16, 16, 1\]"):
    nets.encode(small_params["discrete"], batches.obs(2)[0])  # missing batch axis


@pytest.mark.parametrize("obs_shape", [(96, 96, 2), (100, 100, 1), (96, 64, 1), (96, 96)])
def test_init_rejects_wrong_observation_shape(obs_shape):
  cfg = config_lib.default_config()
  with pytest.raises(ValueError, match=r"\(H, H, C\).*divisible by 16.*\(96, 96, 1\)"):
    nets.make_spec(obs_shape, nets.ActionSpec("discrete", 2), cfg)
  with pytest.raises(ValueError, match=r"\(H, H, C\)"):
    nets.init(jax.random.PRNGKey(0), obs_shape, nets.ActionSpec("discrete", 2), cfg)


@pytest.mark.parametrize("space", [gym.spaces.MultiBinary(3), gym.spaces.MultiDiscrete([2, 3]),
                                   gym.spaces.Box(-1, 1, (2, 2))])
def test_unknown_action_space(space, small_obs_shape, make_config):
  with pytest.raises(TypeError, match="unsupported action space.*Discrete.*Box"):
    nets.init(jax.random.PRNGKey(0), small_obs_shape, space, make_config())


def test_action_spec_validation():
  assert nets.ActionSpec.from_space(gym.spaces.Discrete(5)) == nets.ActionSpec("discrete", 5)
  low, high = np.array([-1.0, 0.0], np.float32), np.array([1.0, 1.0], np.float32)
  box = nets.ActionSpec.from_space(gym.spaces.Box(low, high))
  assert box.kind == "continuous" and box.size == 2 and box.low == (-1.0, 0.0)
  with pytest.raises(ValueError, match="unknown action kind"):
    nets.ActionSpec("multibinary", 3)
  with pytest.raises(ValueError, match="size"):
    nets.ActionSpec("discrete", 0)
  # What the actor stores and executes: shape, dtype, a Discrete space's start; bounds must be finite.
  shifted = nets.ActionSpec.from_space(gym.spaces.Discrete(4, start=1))
  assert (shifted.size, shifted.start, shifted.shape, shifted.dtype) == (4, 1, (), np.int32)
  assert (box.shape, box.dtype, box.start) == ((2,), np.float32, 0)
  with pytest.raises(ValueError, match="finite Box bounds"):
    nets.ActionSpec.from_space(gym.spaces.Box(-np.inf, 1.0, (2,), np.float32))


def test_unknown_config_key_in_configdict(small_obs_shape, make_config):
  cfg = make_config()
  cfg.net.foo = 1  # a ConfigDict from default_config() is unlocked, so the typo goes in silently
  with pytest.raises(KeyError, match=r"net\.foo"):
    nets.init(jax.random.PRNGKey(0), small_obs_shape, nets.ActionSpec("discrete", 2), cfg)


def test_unknown_config_key_in_dict(small_obs_shape, make_config):
  cfg = make_config().to_dict()
  cfg["loss"]["betta"] = 0.5
  with pytest.raises(KeyError, match=r"loss\.betta"):
    nets.init(jax.random.PRNGKey(0), small_obs_shape, nets.ActionSpec("discrete", 2), cfg)
  cfg = make_config().to_dict()
  cfg["extra"] = 1
  with pytest.raises(KeyError, match="'extra'"):
    nets.make_spec(small_obs_shape, nets.ActionSpec("discrete", 2), cfg)


def test_bad_config_values(small_obs_shape, make_config):
  cfg = make_config()
  cfg.net.conv_impl = "fft"
  with pytest.raises(ValueError, match="conv_impl"):
    nets.make_spec(small_obs_shape, nets.ActionSpec("discrete", 2), cfg)
  cfg = make_config()
  cfg.variant = "dreamer"
  with pytest.raises(ValueError, match="variant"):
    nets.make_spec(small_obs_shape, nets.ActionSpec("discrete", 2), cfg)


# ----------------------------------------------------------------------------- initial action mean


def _carracing_policy(cfg, noise: float):
  """Mean executed (clipped) action [3] and the fraction of steps with brake > 0 at init, by Monte Carlo."""
  small = config_lib.default_config()
  small.net.channels, small.net.latent_dim, small.net.hidden = (8, 16), 8, 32
  small.net.init_action_mean = cfg.net.init_action_mean
  small.net.init_log_std = cfg.net.init_log_std
  action = FULL[3][1]
  params = nets.init(jax.random.PRNGKey(0), (16, 16, 3), action, small)
  x = jax.random.normal(jax.random.PRNGKey(1), (256, params.spec.policy_input_dim))
  dist = nets.policy(params, x)
  std = np.sqrt(np.exp(2 * np.asarray(dist.log_std)) + noise ** 2)
  eps = np.random.default_rng(0).normal(size=(64, 256, 3))
  executed = np.clip(np.asarray(dist.loc)[None] + std * eps, action.low, action.high)
  return executed.reshape(-1, 3).mean(0), float((executed[..., 2] > 0).mean())


def test_carracing_initial_policy_accelerates_more_than_it_brakes():
  cfg = presets.load_config_file("carracing")
  assert tuple(cfg.net.init_action_mean) == (0.0, 0.5, -1.0)
  (steer, gas, brake), brake_on = _carracing_policy(cfg, noise=cfg.train.noise_start)
  assert brake < 0.1 * gas and gas > 0.4 and brake_on < 0.1, (gas, brake, brake_on)
  assert abs(steer) < 0.05
  # Without the bias the two pedals start equal: the car brakes as often as it accelerates.
  (_, gas0, brake0), brake_on0 = _carracing_policy(config_lib.default_config(), noise=cfg.train.noise_start)
  assert abs(gas0 - brake0) < 0.02 and brake_on0 > 0.45


def test_init_action_mean_sets_the_actor_bias_and_is_checked():
  cfg = config_lib.default_config()
  cfg.net.channels, cfg.net.latent_dim, cfg.net.hidden = (8, 16), 8, 32
  cfg.net.init_action_mean = (0.0, 0.5, -1.0)
  params = nets.init(jax.random.PRNGKey(0), (16, 16, 3), FULL[3][1], cfg)
  dist = nets.policy(params, jnp.zeros((2, params.spec.policy_input_dim)))
  np.testing.assert_allclose(dist.loc, [[0.0, 0.5, -1.0]] * 2, atol=1e-6)
  with pytest.raises(ValueError, match="init_action_mean"):
    nets.init(jax.random.PRNGKey(0), (16, 16, 1), nets.ActionSpec("discrete", 2), cfg)
  cfg.net.init_action_mean = (0.0, 0.5)
  with pytest.raises(ValueError, match="one value per dimension"):
    nets.init(jax.random.PRNGKey(0), (16, 16, 3), FULL[3][1], cfg)


def test_a_residual_predictor_starts_from_copying_the_latent():
  from conftest import small_config
  c = small_config()
  c.net.pred_residual = True
  spec = nets.ActionSpec("discrete", 3)
  params = nets.init(jax.random.PRNGKey(0), (16, 16, 1), spec, c)
  zeroed = params.replace(predictor=jax.tree_util.tree_map(jnp.zeros_like, params.predictor))
  z = jax.random.normal(jax.random.PRNGKey(1), (5, 8))
  a = jnp.array([0, 1, 2, 0, 1], jnp.int32)
  np.testing.assert_allclose(np.asarray(nets.predict(zeroed, z, a)), np.asarray(z), atol=1e-6)
  plain = params.replace(spec=dataclasses.replace(params.spec, pred_residual=False))
  np.testing.assert_allclose(np.asarray(nets.predict(params, z, a)),
                             np.asarray(z + nets.predict(plain, z, a)), rtol=1e-5, atol=1e-6)
