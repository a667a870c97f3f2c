"""The generic RL losses, each a pure function: GAE advantages, and PPO's clipped surrogate loss
(`ppo_loss`, returning `(loss, metrics)`) on a `PPOBatch`."""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import chex
import jax
import jax.numpy as jnp

from lfa_jax.nets import networks as nets


# ----------------------------------------------------------------------------- GAE


def gae_single(rewards: jax.Array, discounts: jax.Array, values: jax.Array, lam: float) -> jax.Array:
  """GAE for one trajectory: rewards, discounts [T]; values [T+1] -> advantages [T].

  delta_t = r_t + discount_t V_{t+1} - V_t;  A_t = delta_t + discount_t lam A_{t+1}.
  A zero discount cuts both the bootstrap and the lambda chain at an episode end.
  """
  chex.assert_rank([rewards, discounts, values], 1)
  chex.assert_equal_shape([rewards, discounts])
  deltas = rewards + discounts * values[1:] - values[:-1]

  def step(acc, xs):
    delta, discount = xs
    acc = delta + discount * lam * acc
    return acc, acc

  _, adv = jax.lax.scan(step, jnp.zeros((), values.dtype), (deltas, discounts), reverse=True)
  return adv


def gae(rewards: jax.Array, discounts: jax.Array, values: jax.Array, lam: float) -> jax.Array:
  """Batched GAE: rewards, discounts [T, B]; values [T+1, B] -> advantages [T, B]."""
  chex.assert_rank([rewards, discounts, values], 2)
  chex.assert_equal_shape([rewards, discounts])
  if values.shape != (rewards.shape[0] + 1, rewards.shape[1]):
    raise ValueError(f"values must be [T+1, B] = {(rewards.shape[0] + 1, rewards.shape[1])}, got {values.shape}")
  return jax.vmap(gae_single, in_axes=(1, 1, 1, None), out_axes=1)(rewards, discounts, values, lam)


# ----------------------------------------------------------------------------- PPO


class PPOBatch(NamedTuple):
  """One minibatch of policy data. x [M, X] policy inputs; actions [M] or [M, A]; the rest [M].

  noise_std [M]: the std of the exploration noise each continuous action was drawn with, so
  that the old and the new logp are both under N(loc, std^2 + noise_std^2); None: no noise.
  mask [M]: 1 for a sample that counts, 0 for one left out of every term (a step lost to an
  environment crash); None: all count.
  """
  x: jax.Array
  actions: jax.Array
  logp: jax.Array
  advantages: jax.Array
  returns: jax.Array
  noise_std: Any = None
  mask: Any = None


def ppo_loss(params: nets.Params, batch: PPOBatch, clip: float, value_coef: float, entropy_coef: float,
             normalize_advantages: bool = True, q_coef: float = 0.0):
  """Clipped surrogate + value_coef * value MSE - entropy_coef * entropy (+ q_coef * Q MSE).

  The ratio compares behaviour distributions: the new logp is taken under the current policy
  plus the exploration noise the action was drawn with (`batch.noise_std`), like the stored
  logp. The entropy is the policy's own, without the noise.
  """
  chex.assert_rank([batch.logp, batch.advantages, batch.returns], 1)
  if batch.mask is None:
    mean = jnp.mean
  else:  # masked samples count nowhere, the advantage normalisation included
    w = batch.mask.astype(jnp.float32)
    mean = lambda v: jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)
  dist = nets.policy(params, batch.x)
  logp = nets.log_prob(dist, batch.actions, batch.noise_std)
  adv = batch.advantages
  if normalize_advantages and batch.mask is None:
    adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)
  elif normalize_advantages:
    centred = adv - mean(adv)
    adv = centred / (jnp.sqrt(mean(centred ** 2)) + 1e-8)
  log_ratio = logp - batch.logp
  ratio = jnp.exp(log_ratio)
  surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv)
  policy_loss = -mean(surrogate)
  value_loss = 0.5 * mean((nets.value(params, batch.x) - batch.returns) ** 2)
  ent = mean(nets.entropy(dist))
  loss = policy_loss + value_coef * value_loss - entropy_coef * ent
  metrics = {
      "ppo/loss": loss,
      "ppo/policy_loss": policy_loss,
      "ppo/value_loss": value_loss,
      "ppo/entropy": ent,
      "ppo/approx_kl": mean((ratio - 1.0) - log_ratio),
      "ppo/clip_frac": mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32)),
  }
  if params.spec.q_head and q_coef > 0:
    q_loss = 0.5 * mean((nets.q_value(params, batch.x, batch.actions) - batch.returns) ** 2)
    loss = loss + q_coef * q_loss
    metrics.update({"ppo/loss": loss, "ppo/q_loss": q_loss})
  return loss, metrics


def ppo_loss_from_config(params: nets.Params, batch: PPOBatch, loss_cfg: Mapping[str, Any]):
  return ppo_loss(params, batch, loss_cfg["clip"], loss_cfg["value_coef"], loss_cfg["entropy_coef"],
                  loss_cfg["normalize_advantages"], loss_cfg["q_coef"])

