"""The batches of LFA's representation updates: replay pairs (`RepBatch`), rnn_pred's replay sequences
(`SeqRepBatch`) and the rollout samples of the policy term (`PolicyObsBatch`)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax


class RepBatch(NamedTuple):
  """Replay pairs for the representation loss: obs_t, obs_tp1 u8 [B, H, W, C]; actions [B] or [B, A]; mask [B]."""
  obs: jax.Array
  actions: jax.Array
  next_obs: jax.Array
  mask: jax.Array


class SeqRepBatch(NamedTuple):
  """rnn_pred replay sequences: obs u8 [B, L+1, H, W, C]; actions [B, L] or [B, L, A]; mask [B, L] (see
  `agents.lfa_losses.sequence_prediction_loss`)."""
  obs: jax.Array
  actions: jax.Array
  mask: jax.Array


class PolicyObsBatch(NamedTuple):
  """Rollout samples for the policy term: obs u8 [P, H, W, C]; zhat [P, D] as acted; the rest as
  `rl.losses.PPOBatch`."""
  obs: jax.Array
  zhat: jax.Array
  actions: jax.Array
  logp: jax.Array
  advantages: jax.Array
  returns: jax.Array
  noise_std: Any = None
