"""`PPORollout`: what a PPO update reads of a rollout (LFA's and ppo_stack's), time-major [T, N]."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax


class PPORollout(NamedTuple):
  """What a PPO update needs from a rollout, time-major [T, N].

  x [T, N, X] policy inputs as acted (LFA: the stored latents; ppo_stack: the u8 frame
  stacks [T, N, H, W, kC], which its update encodes); actions [T, N] or [T, N, A] as sampled (before
  clipping); logp, values, rewards, discounts [T, N]; last_value [N]. Rewards already
  include the bootstrap gamma * V(final obs) at time-limit truncations; discounts are
  gamma * (1 - done). noise_std [T, N] is the exploration noise std each action was drawn
  with (logp is under N(loc, std^2 + noise_std^2)); None means no noise. mask [T, N] is 0
  at steps left out of the loss (lost to an environment crash; `actor.rollout_targets`
  makes their advantage 0, so the GAE of the steps before them bootstraps from their
  value); None means every step counts.
  """
  x: jax.Array
  actions: jax.Array
  logp: jax.Array
  values: jax.Array
  rewards: jax.Array
  discounts: jax.Array
  last_value: jax.Array
  noise_std: Any = None
  mask: Any = None
