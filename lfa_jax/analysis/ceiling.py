"""How well can any small predictor forecast a frozen encoder's latent? The predictor goal in context.

The health figure `pred_vs_copy` is the agent's predictor error over the error of copying
mu_t as the forecast of mu_{t+1}. How low it can go depends on the environment: where the next
frame depends on things one frame does not show (an object's velocity, a random spawn), no
function of (mu_t, a_t) reaches zero. `predictor_ceiling` measures that limit for a given
encoder: it fits fresh MLP predictors, from scratch and to convergence, on the encoder's mu
over random-policy training frames, and reports their error against copying on held-out
frames. It fits two inputs side by side:

  one frame:   (mu_t, a_t)                        -> mu_{t+1}, the agent's predictor's input;
  two frames:  (mu_{t-1}, a_{t-1}, mu_t, a_t)     -> mu_{t+1}, which can read velocities.

Every fit is residual (mu_t + MLP) and uses Adam. It stops at the step where a validation
split of the training frames (their last block, not the held-out frames) scores best, and the held-out
figure is read at that step, so the held-out frames play no part in choosing it.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax


@dataclasses.dataclass(frozen=True)
class Latents:
  """Encoded random-policy frames: mu [N, D]; actions as vectors [N, A] (one-hot for discrete);
  successor bool [N], True where frame i + 1 follows frame i in the same episode."""
  mu: np.ndarray
  actions: np.ndarray
  successor: np.ndarray

  def __post_init__(self):
    n = self.mu.shape[0]
    if self.mu.ndim != 2 or self.actions.ndim != 2 or self.actions.shape[0] != n or self.successor.shape != (n,):
      raise ValueError(f"Latents needs mu [N, D], actions [N, A] and successor [N]; got {self.mu.shape}, "
                       f"{self.actions.shape} and {self.successor.shape}")


def examples(lat: Latents, history: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(inputs [M, F], mu_t [M, D], mu_{t+1} [M, D]) of every usable step; with `history`, only steps
  whose previous frame is in the same episode, and the inputs hold it."""
  succ = np.asarray(lat.successor, bool)
  idx = np.nonzero(succ)[0]
  if history:
    idx = idx[idx > 0]
    idx = idx[succ[idx - 1]]
  parts = [lat.mu[idx], lat.actions[idx]]
  if history:
    parts = [lat.mu[idx - 1], lat.actions[idx - 1]] + parts
  return np.concatenate(parts, -1).astype(np.float32), lat.mu[idx].astype(np.float32), lat.mu[idx + 1].astype(np.float32)


class _MLP(nn.Module):
  hidden: int
  out: int

  @nn.compact
  def __call__(self, x):
    for _ in range(2):
      x = nn.relu(nn.Dense(self.hidden)(x))
    return nn.Dense(self.out, kernel_init=nn.initializers.zeros_init())(x)  # starts as copying


def _ratio(pred: np.ndarray, cur: np.ndarray, nxt: np.ndarray) -> float:
  copy = float(np.mean(np.sum((cur - nxt) ** 2, -1)))
  return float(np.mean(np.sum((pred - nxt) ** 2, -1))) / copy if copy > 0 else float("nan")


def fit(train: Latents, held: Latents, history: bool, steps: int = 3000, hidden: int = 256, batch: int = 256,
        lr: float = 1e-3, val_share: float = 0.2, every: int = 100, seed: int = 0) -> dict:
  """Fits one residual MLP predictor (module docstring); returns its figures at the best validation step:
  {'history', 'step', 'val_vs_copy', 'held_vs_copy', 'train_vs_copy', 'examples'}."""
  x, cur, nxt = examples(train, history)
  hx, hcur, hnxt = examples(held, history)
  if len(x) < 10 or len(hx) < 2:
    raise ValueError(f"too few consecutive frames to fit a predictor: {len(x)} training, {len(hx)} held-out")
  rng = np.random.default_rng(seed)
  # the validation split is the last block of the training frames, not a random subset: neighbouring
  # frames of one episode are near-copies, and a random split would validate on the fitted episodes
  n_val = max(1, int(len(x) * val_share))
  fit_idx, val = np.arange(len(x) - n_val), np.arange(len(x) - n_val, len(x))
  model = _MLP(hidden, cur.shape[1])
  params = model.init(jax.random.PRNGKey(seed), x[:1])
  opt = optax.adam(lr)
  opt_state = opt.init(params)

  def forward(p, xb, cb):
    return cb + model.apply(p, xb)

  def loss(p, xb, cb, nb):
    return jnp.mean(jnp.sum((forward(p, xb, cb) - nb) ** 2, -1))

  @jax.jit
  def step(p, s, xb, cb, nb):
    grads = jax.grad(loss)(p, xb, cb, nb)
    updates, s = opt.update(grads, s, p)
    return optax.apply_updates(p, updates), s

  apply = jax.jit(forward)
  best = None
  for k in range(1, int(steps) + 1):
    b = fit_idx[rng.integers(0, len(fit_idx), min(batch, len(fit_idx)))]
    params, opt_state = step(params, opt_state, x[b], cur[b], nxt[b])
    if k % every == 0 or k == steps:
      v = _ratio(np.asarray(apply(params, x[val], cur[val])), cur[val], nxt[val])
      if best is None or v < best["val_vs_copy"]:
        best = {"history": bool(history), "step": k, "val_vs_copy": v,
                "held_vs_copy": _ratio(np.asarray(apply(params, hx, hcur)), hcur, hnxt),
                "train_vs_copy": _ratio(np.asarray(apply(params, x[fit_idx], cur[fit_idx])), cur[fit_idx],
                                        nxt[fit_idx]),
                "examples": int(len(x))}
  return best


def encode_frames(params, obs: np.ndarray, actions: np.ndarray, successor: np.ndarray, chunk: int = 256) -> Latents:
  """mu of every frame under `params`' encoder, with the actions as predictor inputs."""
  from lfa_jax.nets import networks as nets
  enc = jax.jit(lambda o: nets.encode(params, o)[0])
  mu = np.concatenate([np.asarray(enc(obs[i:i + chunk]), np.float32) for i in range(0, len(obs), chunk)])
  dtype = jnp.int32 if params.spec.action.discrete else jnp.float32
  vec = np.asarray(nets.action_vector(jnp.asarray(actions, dtype), params.spec), np.float32)
  return Latents(mu, vec, np.asarray(successor, bool))


def predictor_ceiling(params, train_frames, held_frames, steps: int = 3000, hidden: int = 256,
                      seed: int = 0, agent_ratio: Optional[float] = None) -> dict:
  """One-frame and two-frame fits on `params`' frozen encoder (module docstring).

  train_frames and held_frames are `health.HeldOut` random-policy frames. Returns
  {'one_frame': fit figures, 'two_frames': fit figures, 'agent_predictor': agent_ratio}.
  """
  tr = encode_frames(params, train_frames.obs, train_frames.actions, train_frames.successor)
  ho = encode_frames(params, held_frames.obs, held_frames.actions, held_frames.successor)
  return {"one_frame": fit(tr, ho, False, steps, hidden, seed=seed),
          "two_frames": fit(tr, ho, True, steps, hidden, seed=seed),
          "agent_predictor": agent_ratio}
