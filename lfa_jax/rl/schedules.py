"""Schedules linear in training progress: the step-size annealing of the RL updates and the exploration noise."""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp


def rl_updates(config: Mapping[str, Any]) -> int:
  """How many PPO updates (one per rollout) the RL stage makes: Stage 2 runs from
  train.pretrain_steps to train.total_steps in rollouts of num_envs x rollout_len steps
  (a baseline has no Stage 1: its pretrain_steps is 0); 0 if there are no RL steps."""
  t = config["train"]
  size = int(t["num_envs"]) * int(t["rollout_len"])
  return -(-max(0, int(t["total_steps"]) - int(t["pretrain_steps"])) // size)


def linear_fraction(updates_done: jax.Array, n: int) -> jax.Array:
  """1 - updates_done / n, clipped to [1/n, 1] (n at least 1), float32 []."""
  n = max(1, n)
  return jnp.clip(1.0 - jnp.asarray(updates_done, jnp.float32) / n, 1.0 / n, 1.0)


def lr_fraction(updates_done: jax.Array, config: Mapping[str, Any]) -> jax.Array:
  """The step-size multiplier of the RL update that follows `updates_done` PPO updates:
  1 without `optim.anneal_lr`; with it, linear from 1 at the first update to 1/N at the
  last of the N = `rl_updates(config)` (as CleanRL's anneal_lr), float32 []."""
  if not config["optim"].get("anneal_lr", False):
    return jnp.ones((), jnp.float32)
  return linear_fraction(updates_done, rl_updates(config))


def noise_scale(step, total_steps, start: float, end: float) -> jax.Array:
  """Exploration noise std, linear from `start` to `end` over `total_steps`, as float32 []."""
  frac = jnp.clip(jnp.asarray(step, jnp.float32) / max(float(total_steps), 1.0), 0.0, 1.0)
  return jnp.asarray(start + frac * (end - start), jnp.float32)
