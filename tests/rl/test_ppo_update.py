"""Tests for lfa_jax.rl.ppo.train_on_rollout's early stop at a target KL, against a plain-Python loop over the
minibatches."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from lfa_jax.rl import losses
from lfa_jax.rl.rollout import PPORollout
from lfa_jax.rl import ppo

T, N, X, ACTIONS = 8, 4, 5, 3
EPOCHS, MINIBATCH = 3, 8
CLIP = 0.2


def log_policy(params, x):
  """log softmax(x W + b) over the last axis, for x [..., X]."""
  return jax.nn.log_softmax(x @ params["w"] + params["b"].reshape((1,) * (x.ndim - 1) + (-1,)))


def softmax_policy_loss(params, mb: losses.PPOBatch):
  """A linear softmax policy's clipped surrogate; its metrics include the approx KL the early stop reads."""
  logp = jnp.take_along_axis(log_policy(params, mb.x), mb.actions[:, None], axis=-1)[:, 0]
  log_ratio = logp - mb.logp
  ratio = jnp.exp(log_ratio)
  surrogate = jnp.minimum(ratio * mb.advantages, jnp.clip(ratio, 1 - CLIP, 1 + CLIP) * mb.advantages)
  loss = -jnp.mean(surrogate)
  return loss, {"ppo/loss": loss, "ppo/approx_kl": jnp.mean((ratio - 1.0) - log_ratio)}


def problem(seed: int = 0):
  """Params, an optimiser and a rollout acted by those params (so the first minibatch's KL is 0)."""
  rng = np.random.default_rng(seed)
  params = {"w": jnp.asarray(rng.normal(size=(X, ACTIONS)) * 0.1, jnp.float32), "b": jnp.zeros(ACTIONS)}
  x = jnp.asarray(rng.normal(size=(T, N, X)), jnp.float32)
  actions = jnp.asarray(rng.integers(0, ACTIONS, size=(T, N)), jnp.int32)
  logp = jnp.take_along_axis(log_policy(params, x), actions[..., None], axis=-1)[..., 0]
  rollout = PPORollout(
      x=x, actions=actions, logp=logp, values=jnp.asarray(rng.normal(size=(T, N)), jnp.float32),
      rewards=jnp.asarray(rng.normal(size=(T, N)), jnp.float32),
      discounts=jnp.full((T, N), 0.99, jnp.float32), last_value=jnp.zeros(N, jnp.float32))
  return params, optax.adam(0.05), rollout


def run(target_kl: float, seed: int = 0):
  params, opt, rollout = problem(seed)
  update = jax.jit(lambda p, s, k: ppo.train_on_rollout(softmax_policy_loss, opt, p, s, k, rollout.x, rollout,
                                                        lam=0.95, epochs=EPOCHS, minibatch=MINIBATCH,
                                                        target_kl=target_kl))
  return update(params, opt.init(params), jax.random.PRNGKey(7))


def reference(target_kl: float, seed: int = 0):
  """The same update minibatch by minibatch in Python: (params, [approx_kl of each step seen], steps taken, metrics)."""
  params, opt, rollout = problem(seed)
  opt_state = opt.init(params)
  advantages, returns = ppo.gae_targets(rollout.rewards, rollout.discounts, rollout.values, rollout.last_value, 0.95)
  flat = [a.reshape(T * N, *a.shape[2:]) for a in (rollout.x, rollout.actions, rollout.logp, advantages, returns)]
  kls, taken = [], []
  stopped = False
  for key in jax.random.split(jax.random.PRNGKey(7), EPOCHS):
    perm = np.asarray(jax.random.permutation(key, T * N)).reshape(-1, MINIBATCH)
    for idx in perm:
      mb = losses.PPOBatch(*[a[idx] for a in flat])
      (loss, metrics), grads = jax.value_and_grad(softmax_policy_loss, has_aux=True)(params, mb)
      kl = float(metrics["ppo/approx_kl"])
      kls.append(kl)
      if target_kl and (stopped or kl > 1.5 * target_kl):
        stopped = True
        continue
      updates, opt_state = opt.update(grads, opt_state, params)
      params = optax.apply_updates(params, updates)
      taken.append({k: float(v) for k, v in metrics.items()})
  metrics = {k: float(np.mean([m[k] for m in taken])) for k in taken[0]}
  return params, kls, len(taken), metrics


def a_target_that_stops_midway() -> tuple[float, int]:
  """A target_kl whose 1.5x is first exceeded at step k (of the unstopped update), k in its middle third."""
  _, kls, _, _ = reference(0.0)
  steps = len(kls)
  for k in range(steps // 3, 2 * steps // 3):
    if kls[k] > 1.02 * max(kls[:k]):
      return 0.99 * kls[k] / 1.5, k
  raise AssertionError(f"no step in the middle third raises the KL above all before it: {kls}")


def test_early_stop_matches_the_reference_loop():
  target, k = a_target_that_stops_midway()
  steps = EPOCHS * (T * N // MINIBATCH)
  want_params, _, taken, want_metrics = reference(target)
  assert taken == k, (taken, k)  # the step whose KL exceeds the bound is not taken, nor any after it
  out = run(target)
  chex.assert_trees_all_close(out.params, want_params, rtol=1e-5, atol=1e-6)
  assert float(out.metrics["ppo/kl_stop_frac"]) == pytest.approx((steps - k) / steps)
  for name, value in want_metrics.items():
    assert float(out.metrics[name]) == pytest.approx(value, rel=1e-4, abs=1e-7), name
  assert int(out.skipped) == 0
  # the update without the stop takes every step and ends elsewhere
  full = run(0.0)
  assert "ppo/kl_stop_frac" not in full.metrics
  assert float(jnp.max(jnp.abs(full.params["w"] - out.params["w"]))) > 1e-4


def test_a_target_never_reached_changes_no_bit():
  plain, never = run(0.0), run(1e9)
  chex.assert_trees_all_equal(never.params, plain.params)
  chex.assert_trees_all_equal(never.opt_state, plain.opt_state)
  assert float(never.metrics["ppo/kl_stop_frac"]) == 0.0
  assert float(never.metrics["ppo/loss"]) == pytest.approx(float(plain.metrics["ppo/loss"]), rel=1e-5)


def test_negative_target_kl_is_an_error():
  with pytest.raises(ValueError, match="target_kl must be >= 0"):
    run(-0.01)


def test_config_rejects_a_negative_target_kl():
  from lfa_jax import config as config_lib
  config = config_lib.default_config()
  config.train.target_kl = -1.0
  with pytest.raises(ValueError, match="train.target_kl"):
    config_lib.validate(config)
