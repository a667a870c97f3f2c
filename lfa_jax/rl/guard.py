"""The non-finite guard of the update steps: an update whose loss or gradients are not all finite leaves
params and optimiser state as they were. `all_finite` is the test, `keep_if` the selection,
`guarded_apply` one guarded optimiser step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def all_finite(*trees) -> jax.Array:
  """bool []: every element of every leaf of `trees` (losses, gradients) is finite."""
  leaves = jax.tree_util.tree_leaves(trees)
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.array(True)


def keep_if(ok: jax.Array, new, old):
  """`new` where the bool [] `ok` holds, else `old`, leaf by leaf (two pytrees of one structure)."""
  return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def guarded_apply(opt: optax.GradientTransformation, params, opt_state, grads, loss: jax.Array,
                  hold: jax.Array | None = None):
  """One `opt` step of `params` (the pytree trained) by `grads`, kept only if `loss` and `grads` are all finite.

  `hold` (bool []) holds the step back as well, for a caller that has its own reason
  to skip it (PPO's early stop). Returns (params, opt_state, ok): the updated ones where
  ok and not hold, the given ones otherwise; ok says only whether all was finite.
  """
  updates, new_opt_state = opt.update(grads, opt_state, params)
  new_params = optax.apply_updates(params, updates)
  ok = all_finite(loss, grads)
  take = ok if hold is None else ok & ~hold
  return keep_if(take, new_params, params), keep_if(take, new_opt_state, opt_state), ok
