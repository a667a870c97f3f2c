"""Tests for lfa_jax.rl.losses (GAE, the PPO loss) and lfa_jax.agents.lfa_losses (VAE, predictor, joint loss):
references for every loss, PPO clipping, gradient flow."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from lfa_jax.nets import networks as nets
from lfa_jax.agents import lfa_losses
from lfa_jax.rl import losses

LOSS_KEYS = ("beta", "recon", "pred_coef", "policy_coef", "stop_grad_target", "clip", "value_coef",
             "entropy_coef", "normalize_advantages", "q_coef")


def loss_cfg(config, **overrides) -> dict:
  cfg = {k: config.loss[k] for k in LOSS_KEYS}
  cfg.update(overrides)
  return cfg


# ----------------------------------------------------------------------------- VAE


def test_gaussian_kl_against_monte_carlo():
  """KL(q || N(0, I)) = E_q[log q(z) - log p(z)], estimated from 200k samples of z ~ q."""
  mu = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [0.3, 0.1, -0.7]])
  logvar = np.array([[0.0, 0.0, 0.0], [-1.0, 0.5, 0.0], [1.2, -2.0, 0.3]])
  kl = np.asarray(lfa_losses.gaussian_kl(jnp.asarray(mu, jnp.float32), jnp.asarray(logvar, jnp.float32)))
  chex.assert_shape(kl, (3,))
  rng = np.random.default_rng(0)
  n = 200_000
  for b in range(3):
    std = np.exp(0.5 * logvar[b])
    eps = rng.standard_normal((n, 3))
    z = mu[b] + std * eps
    log_q = np.sum(-0.5 * eps ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=-1)
    log_p = np.sum(-0.5 * z ** 2 - 0.5 * np.log(2 * np.pi), axis=-1)
    samples = log_q - log_p
    estimate, stderr = samples.mean(), samples.std(ddof=1) / np.sqrt(n)
    assert abs(kl[b] - estimate) <= 4.0 * stderr + 1e-5, (b, kl[b], estimate, stderr)
  assert kl[0] == 0.0


def test_gaussian_kl_shape_check():
  with pytest.raises(AssertionError):
    lfa_losses.gaussian_kl(jnp.zeros((2, 3)), jnp.zeros((2, 4)))


@pytest.mark.parametrize("kind", ["bce", "mse"])
def test_reconstruction_nll_reference(kind):
  rng = np.random.default_rng(0)
  logits = (4.0 * rng.normal(size=(3, 4, 4, 2))).astype(np.float32)
  logits[0, 0, 0] = [60.0, -60.0]  # saturated: the BCE must stay finite
  target = rng.uniform(size=(3, 4, 4, 2)).astype(np.float32)
  target[0, 0, 0] = [0.0, 1.0]
  got = lfa_losses.reconstruction_nll(jnp.asarray(logits), jnp.asarray(target), kind)
  chex.assert_shape(got, (3,))
  chex.assert_tree_all_finite(got)
  x, t = logits.astype(np.float64), target.astype(np.float64)
  if kind == "bce":
    nll = -(t * special.log_expit(x) + (1 - t) * special.log_expit(-x))
  else:
    nll = 0.5 * (special.expit(x) - t) ** 2
  np.testing.assert_allclose(got, nll.reshape(3, -1).sum(-1), rtol=1e-5)


def test_reconstruction_nll_unknown_kind():
  with pytest.raises(ValueError, match="bce.*mse"):
    lfa_losses.reconstruction_nll(jnp.zeros((1, 2, 2, 1)), jnp.zeros((1, 2, 2, 1)), "l1")


def test_vae_loss_is_nll_plus_beta_kl(small_params, batches):
  params = small_params["discrete"]
  obs = batches.obs(4)
  key = jax.random.PRNGKey(3)
  loss, (metrics, mu) = lfa_losses.vae_loss(params, obs, key, beta=0.5, recon="bce")
  mu_ref, logvar = nets.encode(params, obs)
  chex.assert_trees_all_close(mu, mu_ref)
  z = mu_ref + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu_ref.shape)
  nll = lfa_losses.reconstruction_nll(nets.decode_logits(params, z), obs.astype(np.float32) / 255.0, "bce")
  kl = lfa_losses.gaussian_kl(mu_ref, logvar)
  np.testing.assert_allclose(metrics["vae/recon_nll"], jnp.mean(nll), rtol=1e-5)
  np.testing.assert_allclose(metrics["vae/kl"], jnp.mean(kl), rtol=1e-5)
  np.testing.assert_allclose(loss, jnp.mean(nll) + 0.5 * jnp.mean(kl), rtol=1e-5)
  chex.assert_shape(loss, ())


# ----------------------------------------------------------------------------- prediction


def test_prediction_loss_masked_mean(small_params, batches):
  params = small_params["continuous"]
  mu_t, mu_tp1 = batches.normal(5, 8), batches.normal(5, 8)
  action = batches.actions(params.spec.action, (5,))
  mask = np.array([1, 0, 1, 1, 0], np.float32)
  loss, metrics = lfa_losses.prediction_loss(params, mu_t, action, mu_tp1, mask)
  err = np.sum((np.asarray(nets.predict(params, mu_t, action)) - mu_tp1) ** 2, axis=-1)
  np.testing.assert_allclose(loss, err[mask == 1].mean(), rtol=1e-5)
  assert metrics["pred/loss"] == loss
  # Masked pairs (across an episode end) do not matter, whatever their target.
  moved = mu_tp1.copy()
  moved[mask == 0] += 100.0
  np.testing.assert_allclose(lfa_losses.prediction_loss(params, mu_t, action, moved, mask)[0], loss, rtol=1e-6)
  empty, _ = lfa_losses.prediction_loss(params, mu_t, action, mu_tp1, np.zeros(5, np.float32))
  assert float(empty) == 0.0


def test_prediction_target_is_stop_gradient(small_params, batches):
  """The prediction loss reaches the encoder through mu_{t+1} only with stop_grad_target=False."""
  params = small_params["discrete"]
  batch = batches.rep(params.spec.action)

  def via_target(encoder, stop_grad_target):
    p = params.replace(encoder=encoder)
    mu_t = jax.lax.stop_gradient(nets.encode(p, batch.obs)[0])  # only the target path stays open
    mu_tp1, _ = nets.encode(p, batch.next_obs)
    return lfa_losses.prediction_loss(p, mu_t, batch.actions, mu_tp1, batch.mask, stop_grad_target)[0]

  stopped = jax.grad(via_target)(params.encoder, True)
  open_ = jax.grad(via_target)(params.encoder, False)
  for leaf in jax.tree_util.tree_leaves(stopped):
    np.testing.assert_array_equal(leaf, np.zeros_like(leaf))
  assert float(optax_global_norm(open_)) > 1e-4


def optax_global_norm(tree) -> jax.Array:
  return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


# ----------------------------------------------------------------------------- GAE


def gae_loop(rewards, discounts, values, lam):
  """Plain Python GAE, one column at a time: rewards, discounts [T, B]; values [T+1, B]."""
  t_len, b_len = rewards.shape
  adv = np.zeros((t_len, b_len))
  for b in range(b_len):
    running = 0.0
    for t in reversed(range(t_len)):
      delta = rewards[t, b] + discounts[t, b] * values[t + 1, b] - values[t, b]
      running = delta + discounts[t, b] * lam * running
      adv[t, b] = running
  return adv


def gae_sum(rewards, discounts, values, lam):
  """GAE by its definition: A_t = sum_l (prod_{j<l} lam d_{t+j}) delta_{t+l}."""
  deltas = rewards + discounts * values[1:] - values[:-1]
  t_len = rewards.shape[0]
  adv = np.zeros_like(deltas)
  for t in range(t_len):
    weight = np.ones(rewards.shape[1])
    for l in range(t, t_len):
      adv[t] += weight * deltas[l]
      weight = weight * lam * discounts[l]
  return adv


def test_gae_hand_computed():
  # T = 3, one column, episode end at t = 1 (discount 0), gamma 0.9, lambda 0.5.
  rewards = np.array([[1.0], [2.0], [3.0]], np.float32)
  discounts = np.array([[0.9], [0.0], [0.9]], np.float32)
  values = np.array([[0.5], [1.0], [2.0], [4.0]], np.float32)
  # delta = r + d V' - V: [1 + 0.9 - 0.5, 2 + 0 - 1, 3 + 3.6 - 2] = [1.4, 1.0, 4.6]
  # A_2 = 4.6; A_1 = 1.0 (cut); A_0 = 1.4 + 0.9 * 0.5 * 1.0 = 1.85
  got = losses.gae(jnp.asarray(rewards), jnp.asarray(discounts), jnp.asarray(values), 0.5)
  np.testing.assert_allclose(got, [[1.85], [1.0], [4.6]], rtol=1e-6)


def test_gae_against_python_loop():
  rng = np.random.default_rng(0)
  t_len, b_len, gamma, lam = 13, 5, 0.99, 0.95
  rewards = rng.normal(size=(t_len, b_len)).astype(np.float32)
  values = rng.normal(size=(t_len + 1, b_len)).astype(np.float32)
  done = rng.uniform(size=(t_len, b_len)) < 0.2
  done[4, 0] = done[t_len - 1, 1] = done[0, 2] = True  # ends inside, at the last step, at the first step
  done[:, 3] = False  # one column with no end at all
  discounts = (gamma * (1.0 - done)).astype(np.float32)
  got = jax.jit(losses.gae, static_argnums=3)(rewards, discounts, values, lam)
  chex.assert_shape(got, (t_len, b_len))
  chex.assert_type(got, jnp.float32)
  ref = gae_loop(rewards.astype(np.float64), discounts, values.astype(np.float64), lam)
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(gae_sum(rewards, discounts, values, lam), ref, rtol=1e-5, atol=1e-5)
  # An episode end cuts the chain: A_t = r_t - V_t there, and nothing after it changes earlier advantages.
  np.testing.assert_allclose(got[4, 0], rewards[4, 0] - values[4, 0], rtol=1e-6)
  changed = rewards.copy()
  changed[5:, 0] += 10.0
  np.testing.assert_array_equal(losses.gae(changed, discounts, values, lam)[:5, 0],
                                losses.gae(rewards, discounts, values, lam)[:5, 0])
  # Per-trajectory version agrees column by column.
  np.testing.assert_allclose(losses.gae_single(rewards[:, 3], discounts[:, 3], values[:, 3], lam), ref[:, 3],
                             rtol=1e-5, atol=1e-5)


def test_gae_rank_and_shape_errors():
  t_len, b_len = 4, 3
  r, d, v = np.zeros((t_len, b_len)), np.ones((t_len, b_len)), np.zeros((t_len + 1, b_len))
  with pytest.raises(AssertionError):
    losses.gae(r[:, 0], d[:, 0], v[:, 0], 0.95)  # [T] instead of [T, B]
  with pytest.raises(AssertionError):
    losses.gae(r, d[:-1], v, 0.95)  # rewards and discounts disagree
  with pytest.raises(ValueError, match=r"\[T\+1, B\]"):
    losses.gae(r, d, v[:-1], 0.95)  # values [T, B] instead of [T+1, B]
  with pytest.raises(AssertionError):
    losses.gae_single(r, d, v, 0.95)  # [T, B] where [T] is expected


# ----------------------------------------------------------------------------- PPO


def reference_ppo(logp_new, logp_old, adv, v, returns, ent, clip, value_coef, entropy_coef, normalize):
  if normalize:
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
  ratio = np.exp(logp_new - logp_old)
  surrogate = np.minimum(ratio * adv, np.clip(ratio, 1 - clip, 1 + clip) * adv)
  policy_loss = -surrogate.mean()
  value_loss = 0.5 * np.mean((v - returns) ** 2)
  return {
      "ppo/policy_loss": policy_loss,
      "ppo/value_loss": value_loss,
      "ppo/entropy": ent.mean(),
      "ppo/loss": policy_loss + value_coef * value_loss - entropy_coef * ent.mean(),
      "ppo/clip_frac": np.mean(np.abs(ratio - 1) > clip),
      "ppo/approx_kl": np.mean(ratio - 1 - np.log(ratio)),
  }


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
@pytest.mark.parametrize("normalize", [True, False])
def test_ppo_loss_reference(small_params, batches, kind, normalize):
  params = small_params[kind]
  m = 32
  x = batches.normal(m, 16)
  actions = batches.actions(params.spec.action, (m,))
  dist = nets.policy(params, x)
  logp_new = np.asarray(nets.log_prob(dist, actions), np.float64)
  logp_old = (logp_new + 0.3 * batches.normal(m)).astype(np.float32)
  batch = losses.PPOBatch(x, actions, logp_old, batches.normal(m, offset=0.5), batches.normal(m))
  loss, metrics = losses.ppo_loss(params, batch, 0.2, 0.5, 0.01, normalize, q_coef=0.0)
  ref = reference_ppo(logp_new, logp_old.astype(np.float64), batch.advantages.astype(np.float64),
                      np.asarray(nets.value(params, x), np.float64), batch.returns, np.asarray(nets.entropy(dist)),
                      0.2, 0.5, 0.01, normalize)
  assert 0.0 < ref["ppo/clip_frac"] < 1.0  # the batch has samples on both sides of the clip
  for name, value in ref.items():
    np.testing.assert_allclose(metrics[name], value, rtol=2e-4, atol=1e-5, err_msg=name)
  assert metrics["ppo/loss"] == loss
  # With the Q head and q_coef > 0 the Q regression is added.
  loss_q, metrics_q = losses.ppo_loss(params, batch, 0.2, 0.5, 0.01, normalize, q_coef=0.5)
  q_loss = 0.5 * np.mean((np.asarray(nets.q_value(params, x, actions)) - batch.returns) ** 2)
  np.testing.assert_allclose(metrics_q["ppo/q_loss"], q_loss, rtol=1e-5)
  np.testing.assert_allclose(loss_q, loss + 0.5 * q_loss, rtol=1e-5)


# (ratio, advantage, clipped): clipped means the surrogate is flat in the policy there.
CLIP_CASES = [
    (1.5, 1.0, True),     # ratio above 1 + clip, positive advantage
    (0.6, -1.0, True),    # ratio below 1 - clip, negative advantage
    (1.1, 1.0, False),    # inside the clip range
    (0.9, -1.0, False),
    (1.0, 1.0, False),
    (1.5, -1.0, False),   # outside, but on the side the min() keeps unclipped
    (0.6, 1.0, False),
]


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_ppo_clipping_gradient(small_params, batches, kind):
  """d surrogate / d (logits or mean) is zero exactly for clipped samples and nonzero inside.

  Each case is a one-sample batch, so the gradient with respect to the bias of the
  actor's output layer is the gradient with respect to that sample's logits / mean.
  """
  params = small_params[kind]
  k = len(CLIP_CASES)
  ratio, adv, clipped = (np.array(c) for c in zip(*CLIP_CASES))
  x = batches.normal(k, 16)
  actions = batches.actions(params.spec.action, (k,))
  logp_now = nets.log_prob(nets.policy(params, x), actions)
  logp_old = logp_now - jnp.log(jnp.asarray(ratio, jnp.float32))
  # [K, 1, ...]: K independent one-sample batches.
  batch = jax.tree_util.tree_map(
      lambda a: jnp.asarray(a)[:, None],
      losses.PPOBatch(x, actions, logp_old, adv.astype(np.float32), np.zeros(k, np.float32)))

  def loss(actor, mb):
    p = params.replace(actor=actor)
    return losses.ppo_loss(p, mb, clip=0.2, value_coef=0.0, entropy_coef=0.0, normalize_advantages=False)[0]

  grads = jax.vmap(jax.grad(loss), in_axes=(None, 0))(params.actor, batch)
  d_loc = np.asarray(grads["MLP_0"]["Dense_2"]["bias"])  # [K, A]
  per_case = [d_loc[i] if kind == "discrete" else np.concatenate([d_loc[i], grads["log_std"][i]])
              for i in range(k)]
  for i, is_clipped in enumerate(clipped):
    norm = np.linalg.norm(per_case[i])
    if is_clipped:
      assert norm == 0.0, CLIP_CASES[i]
    else:
      assert norm > 1e-3, CLIP_CASES[i]


# ----------------------------------------------------------------------------- joint representation loss


def test_representation_loss_is_the_weighted_sum(small_params, batches, config):
  params = small_params["discrete"]
  spec = params.spec.action
  batch, policy_batch = batches.rep(spec), batches.policy(spec)
  cfg = loss_cfg(config, pred_coef=0.7, policy_coef=0.3)
  key = jax.random.PRNGKey(5)
  total, metrics = lfa_losses.representation_loss(params, batch, policy_batch, key, cfg)
  expected = metrics["vae/loss"] + 0.7 * metrics["pred/loss"] + 0.3 * metrics["rep/policy_term"]
  np.testing.assert_allclose(total, expected, rtol=1e-6)
  assert metrics["rep/loss"] == total
  # The VAE part is the VAE loss; the policy term is PPO on [mu recomputed, zhat as acted].
  vae, _ = lfa_losses.vae_loss(params, batch.obs, key, cfg["beta"], cfg["recon"])
  np.testing.assert_allclose(metrics["vae/loss"], vae, rtol=1e-6)
  mu_p, _ = nets.encode(params, policy_batch.obs)
  x = nets.policy_input(params.spec, mu_p, policy_batch.zhat)
  ppo, _ = losses.ppo_loss_from_config(params, losses.PPOBatch(x, *policy_batch[2:]), cfg)
  np.testing.assert_allclose(metrics["rep/policy_term"], ppo, rtol=1e-5)
  # Stage 1 (no rollout): no policy term.
  total_1, metrics_1 = lfa_losses.representation_loss(params, batch, None, key, cfg)
  assert "rep/policy_term" not in metrics_1
  np.testing.assert_allclose(total_1, metrics["vae/loss"] + 0.7 * metrics["pred/loss"], rtol=1e-6)


def test_rep_critic_scale_weights_only_the_critic_regression_of_the_policy_term(small_params, batches, config):
  """policy_term(scale) = surrogate + scale * value_coef * value MSE - entropy; the PPO update is untouched."""
  params = small_params["discrete"]
  spec = params.spec.action
  policy_batch = batches.policy(spec)
  base = loss_cfg(config, value_coef=0.5, q_coef=0.0)
  full, m = lfa_losses.policy_term(params, policy_batch, dict(base, rep_critic_scale=1.0))
  assert float(m["ppo/value_loss"]) > 1e-6
  for scale in (0.0, 0.25, 3.0):
    term, ms = lfa_losses.policy_term(params, policy_batch, dict(base, rep_critic_scale=scale))
    expected = (m["ppo/policy_loss"] + scale * 0.5 * m["ppo/value_loss"] - base["entropy_coef"] * m["ppo/entropy"])
    np.testing.assert_allclose(term, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ms["ppo/value_loss"], m["ppo/value_loss"], rtol=1e-6)
  # Without the key, the policy term is the scale-1 one.
  default, _ = lfa_losses.policy_term(params, policy_batch, base)
  np.testing.assert_allclose(default, full, rtol=1e-6)


def test_policy_term_reaches_only_the_encoder_linearly(small_params, batches, config):
  """grad(policy_coef = c) = g0 + c (g1 - g0) for the encoder; nothing else sees the policy term."""
  params = small_params["discrete"]
  spec = params.spec.action
  batch, policy_batch = batches.rep(spec), batches.policy(spec)
  key = jax.random.PRNGKey(7)
  base = loss_cfg(config)

  @jax.jit
  def grads(params, coef):
    cfg = dict(base, policy_coef=coef)
    return jax.grad(lambda p: lfa_losses.representation_loss(p, batch, policy_batch, key, cfg)[0])(params)

  g0, g1, gc = grads(params, 0.0), grads(params, 1.0), grads(params, 0.37)
  # The policy term moves the encoder, and linearly in its coefficient.
  diff = jax.tree_util.tree_map(lambda a, b: a - b, g1.encoder, g0.encoder)
  assert float(optax_global_norm(diff)) > 1e-3
  scale = max(float(jnp.max(jnp.abs(x))) for x in jax.tree_util.tree_leaves(g1.encoder))
  expected = jax.tree_util.tree_map(lambda a, d: a + 0.37 * d, g0.encoder, diff)
  chex.assert_trees_all_close(gc.encoder, expected, atol=1e-5 * scale, rtol=1e-5)
  for coef_grads in (g1, gc):
    # Decoder and predictor see no policy term at all.
    chex.assert_trees_all_close(coef_grads.decoder, g0.decoder, atol=1e-6, rtol=1e-6)
    chex.assert_trees_all_close(coef_grads.predictor, g0.predictor, atol=1e-6, rtol=1e-6)
    # Actor, critic and Q are held fixed in the representation loss (stop-gradient).
    for name in ("actor", "critic", "q"):
      for leaf in jax.tree_util.tree_leaves(getattr(coef_grads, name)):
        np.testing.assert_array_equal(leaf, np.zeros_like(leaf), err_msg=name)
