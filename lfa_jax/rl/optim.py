"""The optimiser of every update step: global-norm clipping, then AdamW (the config's `optim` fields)."""

from __future__ import annotations

from typing import Any, Mapping

import optax


def make_optimizer(optim_cfg: Mapping[str, Any], lr_frac=1.0) -> optax.GradientTransformation:
  """Clipping, then AdamW at `lr_frac * optim.lr`. `lr_frac` may be a traced scalar (`schedules.lr_fraction`):
  the step size is then a value, not a schedule, so the optimiser state has the same structure
  with or without annealing, and checkpoints of either restore into the other."""
  return optax.chain(
      optax.clip_by_global_norm(optim_cfg["max_grad_norm"]),
      optax.adamw(optim_cfg["lr"] * lr_frac, b1=optim_cfg["b1"], b2=optim_cfg["b2"],
                  weight_decay=optim_cfg["weight_decay"]),
  )
