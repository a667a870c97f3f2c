"""Training state and the jitted update steps of the Latent Field Agent.

Two optimiser groups, each Adam(3e-4, 0.9, 0.999) with decoupled weight decay
1e-5 and global-norm clipping at 1.0: the representation group
(encoder, decoder, predictor) and the policy group (actor, critic, Q head).
With `optim.anneal_lr` both groups' Stage 2 step sizes fall linearly to 0 over the
RL stage's PPO updates (`rl.schedules.lr_fraction`); with `optim.pretrain_anneal_lr` the representation's
Stage 1 step size falls linearly to 0 over Stage 1's updates (`pretrain_lr_fraction`).

* `pretrain_step(state, batch)`: Stage 1, L_VAE + L_pred on replay pairs.
* `representation_update(state, batch, policy_batch)`: Stage 2, the joint loss.
* `policy_update(state, rollout)`: `rl.ppo.train_on_rollout` (GAE, then `ppo_epochs` epochs of
  minibatches inside one `lax.scan`) of the actor, critic and Q head, on the latents
  stored at acting time.
* `make_act_fn()`: the jitted acting function the host actor calls. For rnn_pred it
  also takes and returns the LSTM carry, which the actor threads per environment.

Each step is one jit with the state donated. A step whose loss or gradients are
not finite leaves params and optimiser state as they were (`guard.guarded_apply`) and
reports `nonfinite = 1`; it still counts in `rep_steps` / `ppo_steps`, which number the updates
attempted, so the annealed step size of each later update is the one its position in the
schedule gives. `rep_step` and `policy_step` are those steps before jit, with the
config given as `frozen.freeze_config(config)`.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import optax
from flax import struct

from lfa_jax.agents import lfa_losses
from lfa_jax.nets import networks as nets
from lfa_jax import config as config_lib
from lfa_jax.rl import frozen
from lfa_jax.rl import guard
from lfa_jax.rl import losses as rl_losses
from lfa_jax.rl import ppo
from lfa_jax.rl.optim import make_optimizer
from lfa_jax.rl.rollout import PPORollout
from lfa_jax.rl.schedules import linear_fraction, lr_fraction

REP_GROUP = ("encoder", "decoder", "predictor")
POLICY_GROUP = ("actor", "critic", "q")


@struct.dataclass
class TrainState:
  params: nets.Params
  rep_opt_state: Any
  policy_opt_state: Any
  key: jax.Array
  # Updates attempted, skipped ones included, so a skipped update does not shift the step-size
  # schedule (`lr_fraction`, `pretrain_lr_fraction`) of every later one.
  rep_steps: jax.Array      # representation / pre-training updates attempted
  ppo_steps: jax.Array      # policy updates (`policy_step`) attempted
  nonfinite_steps: jax.Array  # updates skipped because of a non-finite loss or gradient


def pretrain_updates(config: Mapping[str, Any]) -> int:
  """How many Stage 1 updates the schedule plans: train.pretrain_epochs x the full batches of
  train.pretrain_batch pairs the replay holds (`config.pretrain_pairs`; episode ends can remove a
  batch or two an epoch, so a run makes at most this many); 0 without pre-training."""
  full_batches = config_lib.pretrain_pairs(config) // config_lib.pretrain_batch(config)
  return int(config["train"]["pretrain_epochs"]) * full_batches


def pretrain_lr_fraction(updates_done: jax.Array, config: Mapping[str, Any]) -> jax.Array:
  """The step-size multiplier of the Stage 1 update that follows `updates_done` of them: 1 without
  `optim.pretrain_anneal_lr`; with it, linear from 1 at the first to 1/N at the last of the
  N = `pretrain_updates(config)`, and 1/N past it (never 0), float32 []."""
  if not config["optim"].get("pretrain_anneal_lr", False):
    return jnp.ones((), jnp.float32)
  return linear_fraction(updates_done, pretrain_updates(config))


def scale_component(name: str, scale: float) -> optax.GradientTransformation:
  """Multiplies the updates of one component of a parameter group (a dict such as {'encoder': ...,
  'predictor': ...}) by `scale`; other components and groups without it pass unchanged."""
  def update(updates, state, params=None):
    del params
    if isinstance(updates, dict) and name in updates:
      updates = dict(updates, **{name: jax.tree_util.tree_map(lambda u: u * scale, updates[name])})
    return updates, state
  return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_rep_optimizer(optim_cfg: Mapping[str, Any], stage1: bool = False,
                       lr_frac=1.0) -> optax.GradientTransformation:
  """The representation group's optimizer: `make_optimizer`, then the predictor's updates times
  `optim.pred_lr_scale`, then, where `optim.pretrain_lr_scale` is not 1, every update times it in
  Stage 1 (`stage1`) and times 1 in Stage 2. Both stages share one optimizer state (`optax.scale`
  keeps none, so the two chains' states have one structure): Adam's update is proportional to its
  step size, so scaling the update is Adam at `pretrain_lr_scale * lr`.
  With both scales 1 this is `make_optimizer` itself, so checkpoints match. `lr_frac` multiplies
  the step size as in `make_optimizer` (Stage 2's or Stage 1's annealing)."""
  scale = float(optim_cfg.get("pred_lr_scale", 1.0))
  stage1_scale = float(optim_cfg.get("pretrain_lr_scale", 1.0))
  parts = [make_optimizer(optim_cfg, lr_frac)]
  if scale != 1.0:
    parts.append(scale_component("predictor", scale))
  if stage1_scale != 1.0:
    parts.append(optax.scale(stage1_scale if stage1 else 1.0))
  return parts[0] if len(parts) == 1 else optax.chain(*parts)


def _group(params: nets.Params, names) -> dict:
  return {n: getattr(params, n) for n in names}


def init_state(key: jax.Array, params: nets.Params, config: Mapping[str, Any]) -> TrainState:
  opt = make_optimizer(config["optim"])
  zero = lambda: jnp.zeros((), jnp.int32)  # distinct buffers: the state is donated
  return TrainState(
      params=params,
      rep_opt_state=make_rep_optimizer(config["optim"]).init(_group(params, REP_GROUP)),
      policy_opt_state=opt.init(_group(params, POLICY_GROUP)),
      key=key, rep_steps=zero(), ppo_steps=zero(), nonfinite_steps=zero())


def _rep_grads(params: nets.Params, loss_fn):
  """Gradient of loss_fn(params) with respect to the representation group only."""
  def wrapped(group):
    return loss_fn(params.replace(**group))
  (loss, metrics), grads = jax.value_and_grad(wrapped, has_aux=True)(_group(params, REP_GROUP))
  return loss, metrics, grads


def rep_step(state: TrainState, batch: lfa_losses.RepBatch, policy_batch, config) -> tuple[TrainState, dict]:
  """One representation update (policy_batch None: Stage 1's L_VAE + L_pred); `config` frozen.

  In Stage 2 it follows the PPO update of its rollout, so with `optim.anneal_lr` it takes that
  update's step-size fraction (`lr_fraction` of ppo_steps - 1). In Stage 1, rep_steps counts
  the updates attempted (a fresh state starts it at 0; a skipped one counts too), and
  `optim.pretrain_anneal_lr` scales the step by `pretrain_lr_fraction` of it."""
  stage1 = policy_batch is None
  if stage1:
    frac = pretrain_lr_fraction(state.rep_steps, config)
  else:
    frac = lr_fraction(jnp.maximum(state.ppo_steps - 1, 0), config)
  opt = make_rep_optimizer(config["optim"], stage1=stage1, lr_frac=frac)
  key, k_loss = jax.random.split(state.key)
  loss_fn = functools.partial(lfa_losses.representation_loss, batch=batch, policy_batch=policy_batch,
                              key=k_loss, loss_cfg=config["loss"])
  loss, metrics, grads = _rep_grads(state.params, loss_fn)
  group, opt_state, ok = guard.guarded_apply(opt, _group(state.params, REP_GROUP), state.rep_opt_state, grads, loss)
  params = state.params.replace(**group)
  metrics = dict(metrics, **{"rep/grad_norm": optax.tree.norm(grads), "nonfinite": 1 - ok.astype(jnp.int32)})
  state = state.replace(params=params, rep_opt_state=opt_state, key=key,
                        rep_steps=state.rep_steps + 1,
                        nonfinite_steps=state.nonfinite_steps + 1 - ok.astype(jnp.int32))
  return state, metrics


def policy_step(state: TrainState, rollout: PPORollout, config) -> tuple[TrainState, dict, tuple]:
  """One PPO update of the policy group on a rollout; `config` frozen.

  Returns (state, metrics, (advantages, returns)).
  """
  loss_cfg, train_cfg = config["loss"], config["train"]
  base = state.params

  def loss_fn(group, mb):
    return rl_losses.ppo_loss_from_config(base.replace(**group), mb, loss_cfg)

  key, k_perm = jax.random.split(state.key)
  frac = lr_fraction(state.ppo_steps, config)
  out = ppo.train_on_rollout(loss_fn, make_optimizer(config["optim"], frac), _group(base, POLICY_GROUP),
                             state.policy_opt_state, k_perm, rollout.x, rollout, lam=loss_cfg["lam"],
                             epochs=train_cfg["ppo_epochs"],
                             minibatch=train_cfg["minibatch"], target_kl=train_cfg["target_kl"])
  ok = (out.skipped == 0).astype(jnp.int32)  # the update is reported non-finite if any minibatch step was skipped
  metrics = dict(out.metrics, **{"nonfinite": 1 - ok, "ppo/advantage_mean": jnp.mean(out.advantages),
                                 "ppo/lr": config["optim"]["lr"] * frac})
  state = state.replace(params=base.replace(**out.params), policy_opt_state=out.opt_state, key=key,
                        ppo_steps=state.ppo_steps + 1, nonfinite_steps=state.nonfinite_steps + 1 - ok)
  return state, metrics, (out.advantages, out.returns)


class Learner:
  """The jitted update steps for one experiment config.

  The config is bound at construction (its values are static: changing one means a
  new Learner); everything that varies during training is a traced argument.
  """

  def __init__(self, config: Mapping[str, Any]):
    self.config = config
    cfg = frozen.freeze_config(config)
    self.pretrain_step = jax.jit(lambda s, b: rep_step(s, b, None, cfg), donate_argnums=0)
    self.representation_update = jax.jit(lambda s, b, p: rep_step(s, b, p, cfg), donate_argnums=0)
    self.policy_update = jax.jit(lambda s, r: policy_step(s, r, cfg), donate_argnums=0)
    self.act = make_act_fn(deterministic=False)
    self.act_deterministic = make_act_fn(deterministic=True)


def _act(params: nets.Params, obs, prev_mu, prev_action, is_first, noise_scale, key, carry=None, *,
         deterministic: bool):
  """Encode, estimate zhat = P(mu_{t-1}, a_{t-1}) (zhat = mu at an episode start), act.

  obs u8 [N, H, W, C]; prev_mu [N, D]; prev_action [N] or [N, A]; is_first bool [N];
  noise_scale f32 []. Continuous actions add N(0, noise_scale^2) exploration noise to the
  policy's sample N(loc, std^2), so the action is drawn from the behaviour distribution
  N(loc, std^2 + noise_scale^2), and logp is that distribution's log-density of the
  (unclipped) action; `ppo_loss` takes the new logp under the same noise. The deterministic
  policy returns the mean and its logp under the policy alone.

  rnn_pred: `carry` [N, carry_dim] is the LSTM carry returned by the previous step. The
  LSTM reads (mu_{t-1}, a_{t-1}) from it and its estimate is zhat; at an episode start
  the returned carry is zero (the LSTM has read nothing of this episode) and zhat = mu.
  """
  spec = params.spec
  mu, _ = nets.encode(params, obs)
  if spec.recurrent:
    if carry is None:
      raise ValueError("variant 'rnn_pred' acts with an LSTM carry: pass carry [N, carry_dim]")
    stepped, pred = nets.predict_step(params, carry, prev_mu, prev_action)
    carry = jnp.where(is_first[:, None], jnp.zeros_like(stepped), stepped)
    zhat = jnp.where(is_first[:, None], mu, pred)
  elif spec.use_predictor:
    zhat = jnp.where(is_first[:, None], mu, nets.predict(params, prev_mu, prev_action))
  else:
    zhat = mu
  x = nets.policy_input(spec, mu, zhat)
  dist = nets.policy(params, x)
  k_sample, k_noise = jax.random.split(key)
  if deterministic:
    action = nets.mode(dist)
  else:
    action = nets.sample(dist, k_sample)
    if not spec.action.discrete:
      action = action + noise_scale * jax.random.normal(k_noise, action.shape)
  noise = None if deterministic or spec.action.discrete else noise_scale
  return nets.ActOutput(action, nets.log_prob(dist, action, noise), nets.value(params, x), mu, zhat,
                       carry if spec.recurrent else None)


def make_act_fn(deterministic: bool = False):
  """Jitted `act(params, obs, prev_mu, prev_action, is_first, noise_scale, key, carry=None) -> nets.ActOutput`.

  `carry` (and ActOutput.carry) only for rnn_pred; see `_act`.
  """
  return jax.jit(functools.partial(_act, deterministic=deterministic))
