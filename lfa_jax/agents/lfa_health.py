"""LFA's representation health: how much the VAE latent carries about frames it never trained on.

A collapsed VAE (posterior = prior, decoder = the mean frame) still trains without
errors and still gives the policy an input, so its failure shows only in figures like
these, computed on a fixed held-out set of frames from a uniform-random policy on
environment seeds apart from training and evaluation (`health_seeds`):

* `kl_total`, `kl_per_dim` [D]: KL(q(z|x) || N(0, I)) averaged over frames.
* `active_units`: latent dimensions whose posterior mean varies across frames,
  Var_frames(mu_d) > `ACTIVE_VAR`.
* `gap_closed_mu`, `gap_closed_sample`: the share of the way from the per-pixel mean
  frame to a perfect reconstruction, in NLL under the run's likelihood:
  (NLL(mean frame) - NLL(recon)) / (NLL(mean frame) - NLL floor), with the
  reconstruction decoded at z = mu or at one posterior sample. The floor is the NLL of
  a perfect reconstruction (decoder mean = target): the targets' entropy for 'bce', the
  normalising constant for 'gaussian', 0 for 'mse'. 0 is the mean frame, 1 is perfect.
* `pixel_r2_mu`, `pixel_r2_sample`: 1 - SSE(recon) / SSE(mean frame), on [0, 1] pixels.
* `pred_vs_copy`: mean ||P(mu_t, a_t) - mu_{t+1}||^2 / mean ||mu_t - mu_{t+1}||^2 over
  consecutive frames of one episode; below 1 the predictor beats copying the latent.

`term_grad_norms` gives the encoder's gradient norm from each term of the
representation loss, so a reader can see what actually trains the encoder.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax.errors import LfaError
from lfa_jax.agents import lfa_losses
from lfa_jax.nets import networks as nets

# Added to seed * 1000 for the held-out environments; training uses seed * 1000 + i (i < num_envs) and the
# evaluation sets (select, dev, report; `lfa_jax.run.evaluation`) seed * 1000 + 1.0e6 to 3.5e6, so
# these episodes are never trained or evaluated on (tests/run/test_eval_seeds.py checks it).
HEALTH_SEED_OFFSET = 5_000_011
# Var over frames of mu_d above which latent dimension d counts as active.
ACTIVE_VAR = 0.01
# Frames per jitted chunk when encoding and decoding the held-out set.
CHUNK = 128


class HealthError(LfaError, RuntimeError):
  """The held-out frames cannot be had, or the agent has no representation to measure."""


@dataclasses.dataclass(frozen=True)
class HeldOut:
  """Random-policy frames: obs u8 [N, H, W, C]; actions [N] or [N, A] taken at obs[i];
  successor bool [N], True where obs[i + 1] follows obs[i] in the same episode."""
  obs: np.ndarray
  actions: np.ndarray
  successor: np.ndarray

  def __len__(self) -> int:
    return int(self.obs.shape[0])


def health_seeds(seed: int, num_envs: int) -> list[int]:
  """Environment seeds of the held-out frames of a run with `seed`."""
  return [int(seed) * 1000 + HEALTH_SEED_OFFSET + i for i in range(int(num_envs))]


def collect_frames(env_fn: Callable[[int], Any], seeds: Sequence[int], frames: int) -> HeldOut:
  """`frames` frames of a uniform-random policy, split evenly over one environment per seed.

  Each environment runs whole episodes (reset on termination or truncation) from its seed;
  its actions come from its action space seeded with the same seed, so the set is fixed.
  They are stored in the policy's form (`ActionSpec.from_env`: a Discrete space's start taken
  off), the form the predictor reads.
  """
  if frames < 2 or not seeds:
    raise ValueError(f"held-out frames need frames >= 2 and at least one seed, got {frames} frames, seeds {seeds}")
  per_env = -(-int(frames) // len(seeds))
  obs, actions, successor = [], [], []
  for seed in seeds:
    try:
      env = env_fn(int(seed))
    except Exception as e:  # noqa: BLE001 - any failure to build the simulator is reported the same way
      raise HealthError(f"cannot collect held-out frames: building the environment failed ({type(e).__name__}: "
                        f"{e}). Install the simulator it needs, or pass frames from elsewhere.") from e
    try:
      spec = nets.ActionSpec.from_space(env.action_space)
      env.action_space.seed(int(seed))
      o, _ = env.reset(seed=int(seed))
      for j in range(per_env):
        a = env.action_space.sample()
        o2, _, term, trunc, _ = env.step(a)
        obs.append(np.asarray(o))
        actions.append(spec.from_env(a))
        ends = bool(term or trunc) or j == per_env - 1
        successor.append(not ends)
        o = env.reset()[0] if term or trunc else o2
    finally:
      env.close()
  n = int(frames)
  succ = np.array(successor[:n], bool)
  succ[-1] = False
  return HeldOut(np.stack(obs[:n]).astype(np.uint8), np.stack(actions[:n]), succ)


def _chunks(n: int):
  for i in range(0, n, CHUNK):
    yield slice(i, min(i + CHUNK, n))


@functools.partial(jax.jit, static_argnames=("recon", "sigma"))
def _frame_stats(params: nets.Params, obs: jax.Array, mean_frame: jax.Array, key: jax.Array, recon: str,
                 sigma: float) -> dict:
  """Per-frame figures of one chunk of frames obs u8 [B, H, W, C]."""
  target = nets.preprocess(obs, params.spec)
  mu, logvar = nets.encode(params, obs)
  z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
  logits_mu, logits_z = nets.decode_logits(params, mu), nets.decode_logits(params, z)
  eps = 1e-4
  logit = lambda p: jnp.log(jnp.clip(p, eps, 1 - eps)) - jnp.log1p(-jnp.clip(p, eps, 1 - eps))
  mean_logits = jnp.broadcast_to(logit(mean_frame), target.shape)
  nll = lambda logits: lfa_losses.reconstruction_nll(logits, target, recon, sigma)
  sse = lambda image: jnp.sum(((image - target) ** 2).reshape(target.shape[0], -1), axis=-1)
  return {
      "mu": mu,
      "kl_dims": lfa_losses.gaussian_kl_per_dim(mu, logvar),
      "nll_mu": nll(logits_mu), "nll_sample": nll(logits_z), "nll_mean": nll(mean_logits),
      "nll_floor": nll(logit(target)),
      "sse_mu": sse(jax.nn.sigmoid(logits_mu)), "sse_sample": sse(jax.nn.sigmoid(logits_z)),
      "sse_mean": sse(jnp.broadcast_to(mean_frame, target.shape)),
  }


@jax.jit
def _prediction_errors(params: nets.Params, mu_t: jax.Array, actions: jax.Array, mu_tp1: jax.Array):
  pred = nets.predict(params, mu_t, actions)
  return jnp.sum((pred - mu_tp1) ** 2, -1), jnp.sum((mu_t - mu_tp1) ** 2, -1)


@jax.jit
def _sequence_prediction(params: nets.Params, mu: jax.Array, actions: jax.Array, reset: jax.Array):
  return nets.predict_sequence(params, mu[None], actions[None], reset[None])[0]


def _check_params(params: nets.Params) -> None:
  if getattr(params, "decoder", None) is None or getattr(params, "encoder", None) is None:
    raise HealthError("this agent has no VAE (encoder and decoder): representation health is defined for the "
                      "LFA agent only, not for the frame-stack baselines")


def measure(params: nets.Params, held: HeldOut, recon: str = "bce", sigma: float = 0.1, seed: int = 0) -> dict:
  """The health figures of `params` on `held` (see the module docstring), as Python floats and lists."""
  _check_params(params)
  obs = np.asarray(held.obs)
  n = obs.shape[0]
  mean_frame = jnp.asarray(np.mean(obs.astype(np.float32) / 255.0, axis=0))
  key = jax.random.PRNGKey(seed)
  parts = [jax.device_get(_frame_stats(params, obs[s], mean_frame, jax.random.fold_in(key, s.start), recon, sigma))
           for s in _chunks(n)]
  cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  mu = cat["mu"]
  kl_dims = cat["kl_dims"].mean(0)
  gap = float(np.mean(cat["nll_mean"] - cat["nll_floor"]))
  out = {
      "frames": int(n),
      "kl_total": float(kl_dims.sum()),
      "kl_per_dim": [float(v) for v in kl_dims],
      "active_units": int(np.sum(mu.var(0) > ACTIVE_VAR)),
      "mu_std_per_dim": [float(v) for v in mu.std(0)],
      "nll_mean_frame": float(np.mean(cat["nll_mean"])),
      "nll_floor": float(np.mean(cat["nll_floor"])),
      "nll_recon_mu": float(np.mean(cat["nll_mu"])),
      "nll_recon_sample": float(np.mean(cat["nll_sample"])),
  }
  for which in ("mu", "sample"):
    out[f"gap_closed_{which}"] = float(np.mean(cat["nll_mean"] - cat[f"nll_{which}"]) / gap) if gap > 0 else 0.0
    out[f"pixel_r2_{which}"] = float(1.0 - np.sum(cat[f"sse_{which}"]) / max(np.sum(cat["sse_mean"]), 1e-12))
  out["pred_vs_copy"] = _pred_vs_copy(params, mu, held)
  return out


def _pred_vs_copy(params: nets.Params, mu: np.ndarray, held: HeldOut) -> Optional[float]:
  spec = params.spec
  if not spec.use_predictor or params.predictor is None:
    return None
  succ = np.asarray(held.successor, bool)
  if not succ.any():
    return None
  actions = jnp.asarray(held.actions, jnp.int32 if spec.action.discrete else jnp.float32)
  if spec.recurrent:
    reset = np.concatenate([[True], ~succ[:-1]])
    pred = np.asarray(_sequence_prediction(params, jnp.asarray(mu), actions, jnp.asarray(reset)))
    idx = np.nonzero(succ)[0]
    pred_err = np.sum((pred[idx] - mu[idx + 1]) ** 2, -1)
    copy_err = np.sum((mu[idx] - mu[idx + 1]) ** 2, -1)
  else:
    idx = np.nonzero(succ)[0]
    pred_err, copy_err = map(np.asarray, _prediction_errors(params, jnp.asarray(mu[idx]), actions[idx],
                                                             jnp.asarray(mu[idx + 1])))
  copy = float(np.mean(copy_err))
  return float(np.mean(pred_err)) / copy if copy > 0 else None


def scalars(figures: Mapping[str, Any], prefix: str = "rep/") -> dict:
  """The scalar figures as metrics (`rep/kl_total`, ...), for metrics.jsonl and TensorBoard."""
  return {f"{prefix}{k}": float(v) for k, v in figures.items() if isinstance(v, (int, float)) and v is not None}


# ----------------------------------------------------------------------------- gradients per term


def loss_terms(encoder, params: nets.Params, batch, policy_batch, key: jax.Array, loss_cfg: Mapping[str, Any]):
  """The weighted terms of the representation loss as a vector, with the encoder as the argument."""
  p = params.replace(encoder=encoder)
  spec = p.spec
  obs = batch.obs.reshape(-1, *batch.obs.shape[2:]) if spec.recurrent else batch.obs
  target = nets.preprocess(obs, spec)
  mu, logvar = nets.encode(p, obs)
  z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
  nll = lfa_losses.reconstruction_nll(nets.decode_logits(p, z), target, loss_cfg["recon"],
                                      loss_cfg.get("recon_sigma", 0.1))
  terms = [jnp.mean(nll), loss_cfg["beta"] * lfa_losses.kl_cost(lfa_losses.gaussian_kl_per_dim(mu, logvar),
                                                                loss_cfg.get("free_bits", 0.0))]
  if spec.use_predictor:
    if spec.recurrent:
      pred, _ = lfa_losses.sequence_prediction_loss(p, mu.reshape(*batch.obs.shape[:2], -1), batch.actions,
                                                    batch.mask, loss_cfg["stop_grad_target"])
    else:
      mu_tp1, _ = nets.encode(p, batch.next_obs)
      pred, _ = lfa_losses.prediction_loss(p, mu, batch.actions, mu_tp1, batch.mask, loss_cfg["stop_grad_target"])
    terms.append(loss_cfg["pred_coef"] * pred)
  if policy_batch is not None:
    _, m = lfa_losses.policy_term(p, policy_batch, loss_cfg)
    c = loss_cfg["policy_coef"]
    critic = loss_cfg.get("rep_critic_scale", 1.0) * (loss_cfg["value_coef"] * m["ppo/value_loss"]
                                                      + loss_cfg["q_coef"] * m.get("ppo/q_loss", 0.0))
    terms += [c * m["ppo/policy_loss"], c * critic, -c * loss_cfg["entropy_coef"] * m["ppo/entropy"]]
  return jnp.stack(terms), loss_term_names(spec, policy_batch is not None)


def term_grad_norms(params: nets.Params, batch, policy_batch, key: jax.Array, loss_cfg: Mapping[str, Any]) -> dict:
  """Norm of the encoder's gradient from each weighted term of the representation loss, and of their sum.

  Returns {'rep/grad_norm/<term>': float} for recon, kl, pred (with a predictor), and with a
  policy batch policy_surrogate (the clipped PPO objective), policy_value (the critic's
  regression, value and Q head) and policy_entropy; plus 'rep/grad_norm/total' and
  'rep/grad_share/<term>' = norm(term) / norm(total). One call costs about one backward
  pass per term, so trainers call it at evaluations, not at every update.
  """
  _check_params(params)
  cfg = {k: loss_cfg[k] for k in loss_cfg}
  norms, names = _term_grad_norms(params, batch, policy_batch, key, _freeze(cfg))
  norms = np.asarray(norms)
  out = {f"rep/grad_norm/{n}": float(v) for n, v in zip(names, norms[:-1])}
  out["rep/grad_norm/total"] = float(norms[-1])
  for n, v in zip(names, norms[:-1]):
    out[f"rep/grad_share/{n}"] = float(v / norms[-1]) if norms[-1] > 0 else 0.0
  return out


def _freeze(cfg: Mapping[str, Any]):
  return tuple(sorted((k, v) for k, v in cfg.items() if isinstance(v, (int, float, str, bool))))


@functools.partial(jax.jit, static_argnames=("frozen_cfg",))
def _term_grad_norms_jit(params, batch, policy_batch, key, frozen_cfg):
  loss_cfg = dict(frozen_cfg)
  fn = lambda enc: loss_terms(enc, params, batch, policy_batch, key, loss_cfg)[0]
  jac = jax.jacrev(fn)(params.encoder)
  leaves = jax.tree_util.tree_leaves(jac)
  per_term = jnp.sqrt(sum(jnp.sum(jnp.reshape(x, (x.shape[0], -1)) ** 2, axis=-1) for x in leaves))
  total = jnp.sqrt(sum(jnp.sum(jnp.sum(x, axis=0) ** 2) for x in leaves))
  return jnp.concatenate([per_term, total[None]])


def _term_grad_norms(params, batch, policy_batch, key, frozen_cfg):
  names = loss_term_names(params.spec, policy_batch is not None)
  return _term_grad_norms_jit(params, batch, policy_batch, key, frozen_cfg), names


def loss_term_names(spec: nets.NetSpec, with_policy: bool) -> list[str]:
  """The names of `loss_terms`' entries, in order."""
  names = ["recon", "kl"] + (["pred"] if spec.use_predictor else [])
  return names + (["policy_surrogate", "policy_value", "policy_entropy"] if with_policy else [])


# ----------------------------------------------------------------------------- during training


class Monitor:
  """Measures a run's representation at its evaluations and books `rep/*` metrics.

  The held-out frames are collected once, at the first call, from `env_fn` on
  `health_seeds(config.seed, config.train.num_envs)`; `config.eval.health_frames = 0`
  turns the monitor off. Batches for the per-term gradient norms come from the caller (a
  replay batch, and in Stage 2 policy-term samples of the latest rollout).
  """

  def __init__(self, config, env_fn: Callable[[int], Any]):
    self.seed = int(config.seed)
    self.frames = int(config.eval.health_frames)
    self.seeds = health_seeds(int(config.seed), int(config.train.num_envs))
    self.loss_cfg = config.loss
    self.env_fn = env_fn
    self.held: Optional[HeldOut] = None

  @property
  def enabled(self) -> bool:
    return self.frames > 0

  def __call__(self, params: nets.Params, batch=None, policy_batch=None, key: Optional[jax.Array] = None) -> dict:
    """The `rep/*` metrics of `params`: health figures, and gradient norms per term when given a batch."""
    if not self.enabled:
      return {}
    if self.held is None:
      self.held = collect_frames(self.env_fn, self.seeds, self.frames)
    out = scalars(measure(params, self.held, self.loss_cfg.recon, float(self.loss_cfg.recon_sigma)))
    if batch is not None:
      key = jax.random.PRNGKey(0) if key is None else key
      out.update(term_grad_norms(params, batch, policy_batch, key, self.loss_cfg))
    return out

  def record(self, writer, step: int, params: nets.Params, batch_fn: Callable[[np.random.Generator], Any],
             policy_batch=None) -> dict:
    """Measures `params` and writes the `rep/*` metrics at `step`.

    `batch_fn(rng)` draws the replay batch for the gradient norms (None: the replay is
    empty); its Generator is seeded by (seed, step), apart from the run's training stream,
    so measuring changes nothing in the run itself.
    """
    if not self.enabled:
      return {}
    batch = batch_fn(np.random.default_rng([self.seed, int(step)]))
    out = self(params, batch, policy_batch, jax.random.PRNGKey(self.seed))
    writer.write(int(step), out)
    return out


# ----------------------------------------------------------------------------- for a saved agent


def held_out_for(config, frames: int) -> HeldOut:
  """The held-out frames of a run's config (the same ones its training logged `rep/*` on)."""
  from lfa_jax import envs as envs_lib
  return collect_frames(envs_lib.make_env_fn(config), health_seeds(int(config.seed), int(config.train.num_envs)),
                        frames)


def write_grid(params: nets.Params, held: HeldOut, out, columns: int = 8) -> None:
  """A PNG of `columns` held-out frames: frame t, its reconstruction at mu, frame t+1, the decoded P(mu_t, a_t)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  _check_params(params)
  idx = np.nonzero(held.successor)[0]
  if idx.size == 0:
    raise HealthError("the held-out set has no consecutive frames to show")
  idx = idx[np.linspace(0, idx.size - 1, columns).astype(int)]
  obs = jnp.asarray(held.obs[idx])
  mu, _ = nets.encode(params, obs)
  recon = np.asarray(nets.decode(params, mu))
  if params.spec.use_predictor and not params.spec.recurrent:
    actions = jnp.asarray(held.actions[idx], jnp.int32 if params.spec.action.discrete else jnp.float32)
    pred = np.asarray(nets.decode(params, nets.predict(params, mu, actions)))
  else:
    pred = np.zeros_like(recon)
  rows = [("frame t", held.obs[idx] / 255.0), ("reconstruction (z = mu)", recon),
          ("frame t+1", held.obs[idx + 1] / 255.0), ("decoded P(mu_t, a_t)", pred)]
  fig, axes = plt.subplots(len(rows), columns, figsize=(1.6 * columns, 1.7 * len(rows)), squeeze=False)
  for r, (name, images) in enumerate(rows):
    for c in range(columns):
      img = images[c]
      axes[r, c].imshow(img[..., 0] if img.shape[-1] == 1 else img, cmap="gray", vmin=0, vmax=1)
      axes[r, c].set_xticks([])
      axes[r, c].set_yticks([])
    axes[r, 0].set_ylabel(name, fontsize=7)
  fig.tight_layout()
  # Atomic, into a folder made if needed: a temporary PNG beside `out`, then a rename.
  out = Path(out)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_name(f".{out.stem}.tmp{out.suffix or '.png'}")
  fig.savefig(tmp, dpi=110)
  plt.close(fig)
  os.replace(tmp, out)
