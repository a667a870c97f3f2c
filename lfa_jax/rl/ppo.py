"""PPO's update on one rollout: GAE advantages and returns, then `epochs` passes over its T x N samples in
random minibatches, each a guarded step (`guard.guarded_apply`) on a caller-supplied loss.

LFA trains its actor and critic on stored latents with it, ppo_stack its encoder, actor and
critic on frame stacks.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from lfa_jax.rl import guard
from lfa_jax.rl import losses


def gae_targets(rewards: jax.Array, discounts: jax.Array, values: jax.Array, last_value: jax.Array,
                lam: float) -> tuple[jax.Array, jax.Array]:
  """(advantages, returns = advantages + values), [T, N], from rewards, discounts, values [T, N] and last_value [N]."""
  advantages = losses.gae(rewards, discounts, jnp.concatenate([values, last_value[None]], axis=0), lam)
  return advantages, advantages + values


class PPOResult(NamedTuple):
  params: Any            # the trained pytree after the update
  opt_state: Any
  metrics: dict          # the loss's metrics, averaged over the epochs x minibatches steps taken
  grad_norm: jax.Array   # f32 []: the global gradient norm, averaged the same way
  skipped: jax.Array     # int32 []: minibatch steps skipped by the non-finite guard
  advantages: jax.Array  # [T, N]
  returns: jax.Array     # [T, N]


def train_on_rollout(loss_fn: Callable, opt: optax.GradientTransformation, params, opt_state, key: jax.Array,
                     inputs: jax.Array, rollout, *, lam: float, epochs: int, minibatch: int,
                     target_kl: float = 0.0) -> PPOResult:
  """PPO's update on one time-major [T, N] rollout.

  `rollout` (a `rollout.PPORollout`, or anything with its fields) has actions, logp, values,
  rewards, discounts [T, N] (actions [T, N, A] when continuous), last_value [N], and noise_std,
  mask [T, N] or None (see `losses.PPOBatch`);
  `inputs` [T, N, ...] is what the loss reads as the batch's x (latents or frame stacks).
  Each of `epochs` passes permutes the T x N samples with its own key (split from `key`)
  and takes one `guarded_apply` step on each run of `minibatch` of them, gathered from the
  flat arrays; `loss_fn(params, batch: losses.PPOBatch) -> (loss, metrics)`, `params`
  being the pytree trained.

  `target_kl` > 0 stops the update early, as Stable-Baselines3 does: a minibatch whose
  `ppo/approx_kl` (the loss's metric, under the params before its step) exceeds
  1.5 x target_kl takes no step, and neither does any later one of this update. The
  metrics then average over the steps taken, and `ppo/kl_stop_frac` is the share left
  out. 0 (the default) never stops, and traces the plain loop.
  """
  if target_kl < 0:
    raise ValueError(f"target_kl must be >= 0 (0: no early stop), got {target_kl!r}")
  advantages, returns = gae_targets(rollout.rewards, rollout.discounts, rollout.values, rollout.last_value, lam)
  t, n = rollout.rewards.shape
  size = t * n
  if size % minibatch:
    raise ValueError(f"rollout size {t}x{n}={size} must be divisible by train.minibatch={minibatch}")
  flat = jax.tree_util.tree_map(
      lambda a: a.reshape(size, *a.shape[2:]),
      losses.PPOBatch(inputs, rollout.actions, rollout.logp, advantages, returns, rollout.noise_std, rollout.mask))

  def gradients(params, idx):
    mb = jax.tree_util.tree_map(lambda a: a[idx], flat)  # a gather: the inputs are never permuted whole
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
    return loss, metrics, grads

  def minibatch_step(carry, idx):
    params, opt_state, skipped = carry
    loss, metrics, grads = gradients(params, idx)
    params, opt_state, ok = guard.guarded_apply(opt, params, opt_state, grads, loss)
    return (params, opt_state, skipped + 1 - ok.astype(jnp.int32)), (metrics, optax.tree.norm(grads))

  def minibatch_step_until_kl(carry, idx):
    params, opt_state, skipped, stopped = carry
    loss, metrics, grads = gradients(params, idx)
    stopped = stopped | (metrics["ppo/approx_kl"] > 1.5 * target_kl)
    params, opt_state, ok = guard.guarded_apply(opt, params, opt_state, grads, loss, hold=stopped)
    skipped = skipped + (~ok & ~stopped).astype(jnp.int32)
    return (params, opt_state, skipped, stopped), (metrics, optax.tree.norm(grads), ~stopped)

  step = minibatch_step if target_kl == 0 else minibatch_step_until_kl

  def epoch(carry, key):
    perm = jax.random.permutation(key, size).reshape(size // minibatch, minibatch)
    return jax.lax.scan(step, carry, perm)

  carry = (params, opt_state, jnp.zeros((), jnp.int32))
  if target_kl == 0:
    (params, opt_state, skipped), (metrics, grad_norm) = jax.lax.scan(epoch, carry, jax.random.split(key, epochs))
    return PPOResult(params, opt_state, jax.tree_util.tree_map(jnp.mean, metrics), jnp.mean(grad_norm), skipped,
                     advantages, returns)
  (params, opt_state, skipped, _), (metrics, grad_norm, taken) = jax.lax.scan(
      epoch, carry + (jnp.array(False),), jax.random.split(key, epochs))
  weight = taken.astype(jnp.float32)
  count = jnp.maximum(jnp.sum(weight), 1.0)  # the first step is always taken unless its KL already exceeds
  mean_taken = lambda m: jnp.sum(m * weight) / count
  metrics = dict(jax.tree_util.tree_map(mean_taken, metrics), **{"ppo/kl_stop_frac": 1.0 - jnp.mean(weight)})
  return PPOResult(params, opt_state, metrics, mean_taken(grad_norm), skipped, advantages, returns)
