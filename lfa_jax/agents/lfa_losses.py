"""The Latent Field Agent's own losses (VAE, latent prediction, the joint representation loss). Each is a
pure function returning `(loss, metrics)`; the PPO loss they build on is `lfa_jax.rl.losses.ppo_loss`.

Reconstruction likelihoods on [0, 1] pixels (`recon`):
  'bce': Bernoulli NLL, summed over pixels (the decoder emits logits).
  'mse': Gaussian NLL with unit variance up to a constant: 0.5 * squared error, summed over pixels.
  'gaussian': Gaussian NLL with mean sigmoid(logits) and a fixed std `sigma`, summed over pixels:
    0.5 * ((x - mean) / sigma)^2 + log(sigma) + 0.5 * log(2 pi) per pixel.
All are averaged over the batch; the KL is the per-example closed form to N(0, I), also averaged.
With `free_bits` > 0 the KL term charges each latent dimension at least `free_bits` nats
(its batch-mean KL clipped from below), so the optimiser gains nothing by pushing a
dimension's information under that floor.
"""

from __future__ import annotations

from typing import Any, Mapping

import chex
import jax
import jax.numpy as jnp

from lfa_jax import config as config_lib
from lfa_jax.data.batches import PolicyObsBatch, RepBatch, SeqRepBatch
from lfa_jax.nets import networks as nets
from lfa_jax.rl.losses import PPOBatch, ppo_loss


# ----------------------------------------------------------------------------- VAE




def gaussian_kl_per_dim(mu: jax.Array, logvar: jax.Array) -> jax.Array:
  """KL(N(mu, exp(logvar)) || N(0, 1)) per example and dimension: [B, D] -> [B, D]."""
  chex.assert_equal_shape([mu, logvar])
  return 0.5 * (jnp.exp(logvar) + mu ** 2 - 1.0 - logvar)


def gaussian_kl(mu: jax.Array, logvar: jax.Array) -> jax.Array:
  """KL(N(mu, exp(logvar)) || N(0, I)) per example: [B, D] -> [B]."""
  return jnp.sum(gaussian_kl_per_dim(mu, logvar), axis=-1)


def pixel_nll(logits: jax.Array, target: jax.Array, kind: str, sigma: float = 0.1) -> jax.Array:
  """Elementwise NLL of `target` in [0, 1] under the decoder's `logits`, same shape as both."""
  chex.assert_equal_shape([logits, target])
  if kind == "bce":
    return jnp.maximum(logits, 0) - logits * target + jnp.log1p(jnp.exp(-jnp.abs(logits)))
  if kind == "mse":
    return 0.5 * (jax.nn.sigmoid(logits) - target) ** 2
  if kind == "gaussian":
    return 0.5 * ((jax.nn.sigmoid(logits) - target) / sigma) ** 2 + jnp.log(sigma) + 0.5 * nets.LOG_2PI
  raise ValueError(f"unknown reconstruction loss {kind!r}; expected one of {config_lib.RECONS}")


def reconstruction_nll(logits: jax.Array, target: jax.Array, kind: str, sigma: float = 0.1) -> jax.Array:
  """Per-example NLL: logits and target [B, H, W, C], target in [0, 1] -> [B]."""
  nll = pixel_nll(logits, target, kind, sigma)
  return jnp.sum(nll.reshape(nll.shape[0], -1), axis=-1)


def kl_cost(kl_per_dim: jax.Array, free_bits: float) -> jax.Array:
  """The KL the loss charges, [B, D] -> []: the batch mean, each dimension's at least `free_bits` nats."""
  chex.assert_rank(kl_per_dim, 2)
  per_dim = jnp.mean(kl_per_dim, axis=0)
  if free_bits > 0:
    per_dim = jnp.maximum(per_dim, free_bits)
  return jnp.sum(per_dim)


def vae_loss(params: nets.Params, obs: jax.Array, key: jax.Array, beta: float, recon: str,
             sigma: float = 0.1, free_bits: float = 0.0):
  """Reconstruction NLL + beta * KL of a batch of observations [B, H, W, C].

  Returns (loss, (metrics, mu)); mu [B, D] is the posterior mean, reused by the prediction loss.
  `vae/kl` logs the true KL; the loss charges `kl_cost` (the same without free bits).
  """
  target = nets.preprocess(obs, params.spec)
  mu, logvar = nets.encode(params, obs)
  z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
  nll = reconstruction_nll(nets.decode_logits(params, z), target, recon, sigma)
  kl_dims = gaussian_kl_per_dim(mu, logvar)
  kl = jnp.sum(kl_dims, axis=-1)
  loss = jnp.mean(nll) + beta * kl_cost(kl_dims, free_bits)
  return loss, ({"vae/loss": loss, "vae/recon_nll": jnp.mean(nll), "vae/kl": jnp.mean(kl)}, mu)


def vae_loss_from_config(params: nets.Params, obs: jax.Array, key: jax.Array, loss_cfg: Mapping[str, Any]):
  return vae_loss(params, obs, key, loss_cfg["beta"], loss_cfg["recon"], loss_cfg.get("recon_sigma", 0.1),
                  loss_cfg.get("free_bits", 0.0))


# ----------------------------------------------------------------------------- prediction


def prediction_loss(params: nets.Params, mu_t: jax.Array, action_t: jax.Array, mu_tp1: jax.Array,
                    mask: jax.Array, stop_grad_target: bool = True):
  """Masked MSE between P(mu_t, a_t) and mu_{t+1}.

  mu_t, mu_tp1 [B, D]; action_t [B] or [B, A]; mask [B] is 0 where s_{t+1} is not the
  successor of s_t in the same episode. The loss is the mean over unmasked examples of
  the per-example squared error summed over latent dimensions.
  """
  chex.assert_equal_shape([mu_t, mu_tp1])
  chex.assert_rank(mask, 1)
  target = jax.lax.stop_gradient(mu_tp1) if stop_grad_target else mu_tp1
  pred = nets.predict(params, mu_t, action_t)
  err = jnp.sum((pred - target) ** 2, axis=-1)
  mask = mask.astype(jnp.float32)
  loss = jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
  return loss, {"pred/loss": loss}


def sequence_prediction_loss(params: nets.Params, mu: jax.Array, actions: jax.Array, mask: jax.Array,
                             stop_grad_target: bool = True):
  """rnn_pred: masked MSE of the LSTM's estimates along replay sequences (truncated BPTT).

  mu [B, L+1, D] posterior means of L+1 consecutive steps of one stream; actions [B, L]
  or [B, L, A]; mask [B, L] is 0 where step j+1 is not the successor of step j in the
  same episode. The LSTM reads (mu_j, a_j) for j < L and its estimate is compared with
  mu_{j+1}. Its carry starts at zero and is reset before step j wherever pair j-1 is
  masked (step j starts a new episode), so no estimate depends on another episode, and
  the gradient flows back through at most L steps. The loss is the mean over unmasked
  pairs of the squared error summed over latent dimensions, as in `prediction_loss`.
  """
  chex.assert_rank([mu, mask], [3, 2])
  b, length = mask.shape
  chex.assert_shape(mu, (b, length + 1, None))
  mask = mask.astype(jnp.float32)
  reset = jnp.concatenate([jnp.ones((b, 1), bool), mask[:, :-1] == 0], axis=1)
  pred = nets.predict_sequence(params, mu[:, :-1], actions, reset)
  target = jax.lax.stop_gradient(mu[:, 1:]) if stop_grad_target else mu[:, 1:]
  err = jnp.sum((pred - target) ** 2, axis=-1)
  loss = jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
  return loss, {"pred/loss": loss}


# ----------------------------------------------------------------------------- joint representation loss
# The batches it reads (`RepBatch`, `SeqRepBatch`, `PolicyObsBatch`) are `lfa_jax.data.batches`.


def representation_loss(params: nets.Params, batch: RepBatch | SeqRepBatch, policy_batch: PolicyObsBatch | None,
                        key: jax.Array, loss_cfg: Mapping[str, Any]):
  """L_VAE + pred_coef * L_pred + policy_coef * L_policy.

  `batch` is a RepBatch of pairs, or for rnn_pred a SeqRepBatch of sequences: L_VAE then
  covers every frame of the sequences and L_pred is `sequence_prediction_loss`.

  L_policy is the PPO loss of rollout samples with mu_t recomputed by the current encoder
  (zhat_t as acted, stop-gradient). Actor and critic are held fixed here: the policy term
  trains only the encoder; `learner.policy_step` trains the actor and critic. With
  `policy_batch=None` (Stage 1) the policy term is absent.
  """
  if params.spec.recurrent:
    frames = batch.obs.reshape(-1, *batch.obs.shape[2:])
    vae, (metrics, mu) = vae_loss_from_config(params, frames, key, loss_cfg)
    pred, pred_metrics = sequence_prediction_loss(params, mu.reshape(*batch.obs.shape[:2], -1), batch.actions,
                                                  batch.mask, loss_cfg["stop_grad_target"])
    total = vae + loss_cfg["pred_coef"] * pred
    metrics = dict(metrics, **pred_metrics)
  else:
    vae, (metrics, mu_t) = vae_loss_from_config(params, batch.obs, key, loss_cfg)
    total = vae
    metrics = dict(metrics)
  if params.spec.use_predictor and not params.spec.recurrent:
    mu_tp1, _ = nets.encode(params, batch.next_obs)
    pred, pred_metrics = prediction_loss(params, mu_t, batch.actions, mu_tp1, batch.mask,
                                         loss_cfg["stop_grad_target"])
    total = total + loss_cfg["pred_coef"] * pred
    metrics.update(pred_metrics)
  if policy_batch is not None:
    pol, _ = policy_term(params, policy_batch, loss_cfg)
    total = total + loss_cfg["policy_coef"] * pol
    metrics["rep/policy_term"] = pol
  metrics["rep/loss"] = total
  return total, metrics


def policy_term(params: nets.Params, policy_batch: PolicyObsBatch, loss_cfg: Mapping[str, Any]):
  """The PPO loss of rollout samples with mu_t recomputed by the current encoder: (loss, PPO metrics).

  zhat_t is taken as acted (stop-gradient) and the actor, critic and Q head are held fixed,
  so the gradient of this term reaches the encoder only. `rep_critic_scale` multiplies the
  critic's regression weights (value_coef, q_coef) here.
  """
  frozen = params.replace(actor=jax.lax.stop_gradient(params.actor),
                          critic=jax.lax.stop_gradient(params.critic),
                          q=jax.lax.stop_gradient(params.q))
  mu_p, _ = nets.encode(params, policy_batch.obs)
  x = nets.policy_input(params.spec, mu_p, jax.lax.stop_gradient(policy_batch.zhat))
  scale = loss_cfg.get("rep_critic_scale", 1.0)
  return ppo_loss(
      frozen, PPOBatch(x, policy_batch.actions, policy_batch.logp, policy_batch.advantages, policy_batch.returns,
                       policy_batch.noise_std),
      loss_cfg["clip"], scale * loss_cfg["value_coef"], loss_cfg["entropy_coef"], loss_cfg["normalize_advantages"],
      scale * loss_cfg["q_coef"])
