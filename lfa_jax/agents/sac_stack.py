"""`sac_stack`: SAC on k stacked frames with LFA's CNN, twin critics, target networks, automatic entropy tuning.

Networks (all on `stack.features`, LFA's Encoder on the stack, 2D wide):
  encoder   trained by the critic loss only; the actor sees its features under
            stop-gradient (the SAC-AE / DrQ arrangement, stable from pixels).
  critic    twin Q MLPs (LFA's 2 x 256 MLP): continuous Q_i(f, a) -> [B],
            discrete Q_i(f) -> [B, n] (one value per action).
  target    Polyak copies of the encoder and both critics, tau = sac.tau.
  actor     continuous: mean and log-std (squashed smoothly into [-5, 2]) of a
            Gaussian u, action a = low + (tanh(u) + 1) (high - low) / 2, in the
            Box bounds; discrete: categorical logits.
  log_alpha entropy temperature, tuned towards the target entropy: -A for
            continuous (Haarnoja et al. 2018), sac.target_entropy_scale * log(n)
            for discrete (Christodoulou 2019).

Continuous log-probabilities are densities of the executed action a in the
environment's units: log N(u; mean, std) - sum_i log |da_i / du_i| with
da/du = (high - low) / 2 * (1 - tanh(u)^2), so the entropy target of -A is in
those units too.

Discrete SAC (Christodoulou 2019) takes exact expectations over the actions:
  V(s')    = sum_a pi(a|s') [min_i Qtarg_i(s', a) - alpha log pi(a|s')]
  y        = r + gamma (1 - terminated) V(s')
  L_actor  = E_s sum_a pi(a|s) [alpha log pi(a|s) - min_i Q_i(s, a)]
  L_alpha  = log_alpha * (H[pi(.|s)] - target)   (alpha rises when H < target)
Continuous SAC uses one reparameterised sample instead of the sums.

`update(state, batch)` is one jit: the critic step (encoder + twin critics), the
actor step on the updated critics, the temperature step, then the Polyak update
of the targets. The optimiser is LFA's (AdamW 3e-4, wd 1e-5, clip 1.0) for the
critic and the actor, plain Adam(optim.lr) for log_alpha. Time-limit truncations
bootstrap (only `terminated` stops the target); rewards are scaled by
loss.reward_scale inside the update. The non-finite guard (`guard.all_finite`,
`guard.keep_if`) covers the whole update: if any of the three losses or gradients is not
finite, none of the steps is applied.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from lfa_jax import envs as envs_lib
from lfa_jax import hardware
from lfa_jax.nets import networks as nets
from lfa_jax.rl import frozen
from lfa_jax.rl import guard
from lfa_jax.rl.optim import make_optimizer
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.agents import stack
from lfa_jax.data import framestack

ALGO = "sac_stack"
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclasses.dataclass(frozen=True)
class SACSpec:
  obs_shape: tuple
  action: nets.ActionSpec
  conv_impl: str  # `layers.IMPLS`; every config sets net.conv_impl
  latent_dim: int = 32
  channels: tuple = (32, 64, 128, 256)
  hidden: int = 256
  compute_dtype: str = "float32"
  input_norm: str = "none"  # net.input_norm: how each frame of the stack is normalised (`stack.features`)

  @property
  def feature_dim(self) -> int:
    return 2 * self.latent_dim

  @property
  def low(self) -> np.ndarray:
    return np.asarray(self.action.low, np.float32)

  @property
  def high(self) -> np.ndarray:
    return np.asarray(self.action.high, np.float32)


@struct.dataclass
class SACParams:
  encoder: Any
  actor: Any
  critic: Any  # {"q1": ..., "q2": ...}
  target_encoder: Any
  target_critic: Any
  log_alpha: jax.Array
  spec: SACSpec = struct.field(pytree_node=False)


@struct.dataclass
class SACState:
  params: SACParams
  critic_opt_state: Any
  actor_opt_state: Any
  alpha_opt_state: Any
  key: jax.Array
  updates: jax.Array          # update calls applied
  nonfinite_steps: jax.Array  # update calls skipped for a non-finite loss or gradient


# ----------------------------------------------------------------------------- networks


def make_spec(obs_shape, action_spec: nets.ActionSpec, config) -> SACSpec:
  net = config.net
  stack.encoder_module(config, obs_shape)
  return SACSpec(obs_shape=tuple(int(s) for s in obs_shape), action=action_spec, conv_impl=net.conv_impl,
                 latent_dim=int(net.latent_dim), channels=tuple(int(c) for c in net.channels), hidden=int(net.hidden),
                 compute_dtype=hardware.resolve_compute_dtype(net.compute_dtype), input_norm=net.input_norm)


def _modules(spec: SACSpec):
  n_out = spec.action.size if spec.action.discrete else 2 * spec.action.size
  return dict(encoder=nets.Encoder(spec.channels, spec.latent_dim, spec.conv_impl, jnp.dtype(spec.compute_dtype)),
              actor=nets.MLP(spec.hidden, n_out, out_scale=0.01),
              q=nets.MLP(spec.hidden, spec.action.size if spec.action.discrete else 1))


def _critic_input_dim(spec: SACSpec) -> int:
  return spec.feature_dim + (0 if spec.action.discrete else spec.action.size)


@functools.partial(jax.jit, static_argnums=(1, 2))
def init_params(key: jax.Array, spec: SACSpec, init_alpha: float) -> SACParams:
  m = _modules(spec)
  k_enc, k_act, k_q1, k_q2 = jax.random.split(key, 4)
  encoder = m["encoder"].init(k_enc, jnp.zeros((1, *spec.obs_shape), jnp.float32))["params"]
  q_in = jnp.zeros((1, _critic_input_dim(spec)), jnp.float32)
  critic = {"q1": m["q"].init(k_q1, q_in)["params"], "q2": m["q"].init(k_q2, q_in)["params"]}
  copy = lambda t: jax.tree_util.tree_map(lambda x: x + 0.0, t)  # distinct buffers (the state is donated)
  return SACParams(encoder=encoder,
                   actor=m["actor"].init(k_act, jnp.zeros((1, spec.feature_dim), jnp.float32))["params"],
                   critic=critic, target_encoder=copy(encoder), target_critic=copy(critic),
                   log_alpha=jnp.asarray(math.log(init_alpha), jnp.float32), spec=spec)


def features(spec: SACSpec, enc_params, obs: jax.Array) -> jax.Array:
  if tuple(obs.shape[1:]) != spec.obs_shape:
    raise ValueError(f"stacks must have shape [B, {', '.join(map(str, spec.obs_shape))}], got {obs.shape}")
  return stack.features(_modules(spec)["encoder"], enc_params, obs, spec.input_norm)


def q_values(spec: SACSpec, critic, f: jax.Array, action=None) -> tuple[jax.Array, jax.Array]:
  """Twin Q: continuous (f [B, F], action [B, A]) -> ([B], [B]); discrete f -> ([B, n], [B, n])."""
  q = _modules(spec)["q"]
  if spec.action.discrete:
    return q.apply({"params": critic["q1"]}, f), q.apply({"params": critic["q2"]}, f)
  x = jnp.concatenate([f, action.astype(jnp.float32)], axis=-1)
  return q.apply({"params": critic["q1"]}, x)[..., 0], q.apply({"params": critic["q2"]}, x)[..., 0]


def actor_out(spec: SACSpec, actor, f: jax.Array):
  """Discrete: logits [B, n]. Continuous: (mean [B, A], log_std [B, A]) with log_std in [LOG_STD_MIN, LOG_STD_MAX]."""
  out = _modules(spec)["actor"].apply({"params": actor}, f)
  if spec.action.discrete:
    return out
  mean, raw = jnp.split(out, 2, axis=-1)
  log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)
  return mean, log_std


# ----------------------------------------------------------------------------- tanh-squashed Gaussian


def squash(u: jax.Array, low, high) -> jax.Array:
  """u [B, A] -> a = low + (tanh(u) + 1) (high - low) / 2, in [low, high]."""
  low, high = jnp.broadcast_to(jnp.asarray(low, jnp.float32), u.shape), jnp.broadcast_to(
      jnp.asarray(high, jnp.float32), u.shape)
  return low + 0.5 * (high - low) * (jnp.tanh(u) + 1.0)


def squashed_log_prob(mean: jax.Array, log_std: jax.Array, u: jax.Array, low, high) -> jax.Array:
  """log density of a = squash(u) for u ~ N(mean, exp(log_std)^2), in the action's units: [B]."""
  gauss = jnp.sum(-0.5 * ((u - mean) * jnp.exp(-log_std)) ** 2 - log_std - 0.5 * nets.LOG_2PI, axis=-1)
  half_range = jnp.broadcast_to(0.5 * (jnp.asarray(high, jnp.float32) - jnp.asarray(low, jnp.float32)), u.shape)
  # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u)), stable for large |u|.
  log_dtanh = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
  return gauss - jnp.sum(jnp.log(half_range) + log_dtanh, axis=-1)


def sample_squashed(spec: SACSpec, mean, log_std, key) -> tuple[jax.Array, jax.Array]:
  """(action [B, A] in the bounds, its log-density [B]), reparameterised."""
  u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
  return squash(u, spec.low, spec.high), squashed_log_prob(mean, log_std, u, spec.low, spec.high)


# ----------------------------------------------------------------------------- targets and losses


def discrete_soft_value(logits: jax.Array, q1: jax.Array, q2: jax.Array, alpha) -> jax.Array:
  """sum_a pi(a) [min(q1, q2)(a) - alpha log pi(a)]: logits, q1, q2 [B, n] -> [B]."""
  logp = jax.nn.log_softmax(logits, axis=-1)
  return jnp.sum(jnp.exp(logp) * (jnp.minimum(q1, q2) - alpha * logp), axis=-1)


def td_target(rewards: jax.Array, terminated: jax.Array, next_value: jax.Array, gamma: float) -> jax.Array:
  """r + gamma (1 - terminated) V(s'): all [B]."""
  return rewards + gamma * (1.0 - terminated) * next_value


def target_entropy(spec: SACSpec, discrete_scale: float) -> float:
  if spec.action.discrete:
    return float(discrete_scale) * math.log(spec.action.size)
  return -float(spec.action.size)


def polyak(target, online, tau: float):
  return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def critic_loss(enc_critic: dict, params: SACParams, batch: framestack.Transitions, key, gamma: float,
                reward_scale: float):
  """0.5 sum_i mean (Q_i(s, a) - y)^2, with y from the target networks; returns (loss, (metrics, features))."""
  spec = params.spec
  alpha = jnp.exp(params.log_alpha)
  f = features(spec, enc_critic["encoder"], batch.obs)
  f_next = jax.lax.stop_gradient(features(spec, params.encoder, batch.next_obs))
  f_next_t = features(spec, params.target_encoder, batch.next_obs)
  if spec.action.discrete:
    q1_t, q2_t = q_values(spec, params.target_critic, f_next_t)
    next_v = discrete_soft_value(actor_out(spec, params.actor, f_next), q1_t, q2_t, alpha)
    q1_all, q2_all = q_values(spec, enc_critic["critic"], f)
    a = batch.actions.astype(jnp.int32)[:, None]
    q1, q2 = jnp.take_along_axis(q1_all, a, axis=-1)[:, 0], jnp.take_along_axis(q2_all, a, axis=-1)[:, 0]
  else:
    mean, log_std = actor_out(spec, params.actor, f_next)
    a_next, logp_next = sample_squashed(spec, mean, log_std, key)
    q1_t, q2_t = q_values(spec, params.target_critic, f_next_t, a_next)
    next_v = jnp.minimum(q1_t, q2_t) - alpha * logp_next
    q1, q2 = q_values(spec, enc_critic["critic"], f, batch.actions)
  y = jax.lax.stop_gradient(td_target(batch.rewards * reward_scale, batch.terminated, next_v, gamma))
  loss = 0.5 * jnp.mean((q1 - y) ** 2) + 0.5 * jnp.mean((q2 - y) ** 2)
  return loss, ({"sac/critic_loss": loss, "sac/q1": jnp.mean(q1), "sac/target": jnp.mean(y)}, f)


def actor_loss(actor, params: SACParams, f: jax.Array, key):
  """Returns (loss, (metrics, entropy estimate)); f [B, F] is held fixed (no gradient to the encoder)."""
  spec = params.spec
  alpha = jnp.exp(params.log_alpha)
  f = jax.lax.stop_gradient(f)
  critic = jax.lax.stop_gradient(params.critic)
  if spec.action.discrete:
    logp = jax.nn.log_softmax(actor_out(spec, actor, f), axis=-1)
    probs = jnp.exp(logp)
    q1, q2 = q_values(spec, critic, f)
    loss = jnp.mean(jnp.sum(probs * (alpha * logp - jnp.minimum(q1, q2)), axis=-1))
    ent = jnp.mean(-jnp.sum(probs * logp, axis=-1))
  else:
    mean, log_std = actor_out(spec, actor, f)
    a, logp = sample_squashed(spec, mean, log_std, key)
    q1, q2 = q_values(spec, critic, f, a)
    loss = jnp.mean(alpha * logp - jnp.minimum(q1, q2))
    ent = -jnp.mean(logp)
  return loss, ({"sac/actor_loss": loss, "sac/entropy": ent}, ent)


def alpha_loss(log_alpha: jax.Array, entropy: jax.Array, target: float) -> jax.Array:
  """log_alpha * (H - target): descending it raises alpha when the entropy is below target."""
  return log_alpha * jax.lax.stop_gradient(entropy - target)


# ----------------------------------------------------------------------------- the update step


def _optimizers(config):
  return make_optimizer(config["optim"]), optax.adam(config["optim"]["lr"])


def init_state(key: jax.Array, params: SACParams, config) -> SACState:
  opt, alpha_opt = _optimizers(config)
  zero = lambda: jnp.zeros((), jnp.int32)
  return SACState(params=params,
                  critic_opt_state=opt.init({"encoder": params.encoder, "critic": params.critic}),
                  actor_opt_state=opt.init(params.actor), alpha_opt_state=alpha_opt.init(params.log_alpha),
                  key=key, updates=zero(), nonfinite_steps=zero())


def build(config, obs_shape, action_space) -> SACState:
  key = jax.random.PRNGKey(int(config.seed))
  k_init, k_learner = jax.random.split(key)
  spec = make_spec(obs_shape, nets.ActionSpec.from_space(action_space), config)
  return init_state(k_learner, init_params(k_init, spec, float(config.sac.init_alpha)), config)


def update_step(state: SACState, batch: framestack.Transitions, config) -> tuple[SACState, dict]:
  """One SAC update on a batch of transitions (see the module docstring); `config` frozen (`frozen.freeze_config`)."""
  sac, loss_cfg = config["sac"], config["loss"]
  opt, alpha_opt = _optimizers(config)
  params = state.params
  key, k_critic, k_actor = jax.random.split(state.key, 3)

  group = {"encoder": params.encoder, "critic": params.critic}
  (c_loss, (c_metrics, f)), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
      group, params, batch, k_critic, loss_cfg["gamma"], loss_cfg["reward_scale"])
  updates, critic_opt_state = opt.update(c_grads, state.critic_opt_state, group)
  group = optax.apply_updates(group, updates)
  new = params.replace(encoder=group["encoder"], critic=group["critic"])

  (a_loss, (a_metrics, ent)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(new.actor, new, f, k_actor)
  updates, actor_opt_state = opt.update(a_grads, state.actor_opt_state, new.actor)
  new = new.replace(actor=optax.apply_updates(new.actor, updates))

  target = target_entropy(params.spec, sac["target_entropy_scale"])
  al_loss, al_grad = jax.value_and_grad(alpha_loss)(params.log_alpha, ent, target)
  updates, alpha_opt_state = alpha_opt.update(al_grad, state.alpha_opt_state, params.log_alpha)
  new = new.replace(log_alpha=optax.apply_updates(params.log_alpha, updates))

  tau = sac["tau"]
  new = new.replace(target_encoder=polyak(params.target_encoder, new.encoder, tau),
                    target_critic=polyak(params.target_critic, new.critic, tau))

  ok = guard.all_finite(c_loss, a_loss, al_loss, c_grads, a_grads, al_grad)
  opt_states = guard.keep_if(ok, (critic_opt_state, actor_opt_state, alpha_opt_state),
                             (state.critic_opt_state, state.actor_opt_state, state.alpha_opt_state))
  bad = 1 - ok.astype(jnp.int32)
  new_state = state.replace(params=guard.keep_if(ok, new, params), critic_opt_state=opt_states[0],
                            actor_opt_state=opt_states[1], alpha_opt_state=opt_states[2], key=key,
                            updates=state.updates + ok.astype(jnp.int32), nonfinite_steps=state.nonfinite_steps + bad)
  metrics = dict(c_metrics, **a_metrics, **{"sac/alpha": jnp.exp(new_state.params.log_alpha),
                                            "sac/alpha_loss": al_loss, "sac/critic_grad_norm": optax.tree.norm(c_grads),
                                            "nonfinite": bad})
  return new_state, metrics


def make_update(config):
  """Jitted `update(state, batch: Transitions) -> (state, metrics)` of one seed, the state donated.

  Over a seed axis: `lfa_jax.run.seeds.over_seeds(update_step, n, seed_exec)`, as the agent does.
  """
  cfg = frozen.freeze_config(config)
  return jax.jit(lambda s, b: update_step(s, b, cfg), donate_argnums=0)


# ----------------------------------------------------------------------------- acting


def _act(params: SACParams, obs, key, deterministic: bool) -> jax.Array:
  spec = params.spec
  f = features(spec, params.encoder, obs)
  if spec.action.discrete:
    logits = actor_out(spec, params.actor, f)
    if deterministic:
      return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return jax.random.categorical(key, logits).astype(jnp.int32)
  mean, log_std = actor_out(spec, params.actor, f)
  if deterministic:
    return squash(mean, spec.low, spec.high)
  return sample_squashed(spec, mean, log_std, key)[0]


act = jax.jit(functools.partial(_act, deterministic=False))
_act_det = jax.jit(functools.partial(_act, deterministic=True))


def act_deterministic(params: SACParams, obs) -> jax.Array:
  return _act_det(params, obs, jax.random.PRNGKey(0))  # the key is unused


def param_counts(params: SACParams) -> dict:
  """Trained parameters per component; the targets are copies and listed apart, not in the total."""
  counts = {"encoder": stack.tree_size(params.encoder), "actor": stack.tree_size(params.actor),
            "critic": stack.tree_size(params.critic), "log_alpha": 1}
  counts["total"] = sum(counts.values())
  counts["targets (not trained)"] = stack.tree_size(params.target_encoder) + stack.tree_size(params.target_critic)
  return counts


# ----------------------------------------------------------------------------- in the training loop

EVAL_POLICIES = stack.EVAL_POLICIES
summary_label = stack.summary_label


def check_evaluation(policy: str, video) -> None:
  """Raises UsageError for a video or a sampled policy (`stack.check_evaluation`)."""
  stack.check_evaluation("sac_stack", policy, video)


def evaluate_saved(saved, seeds: Sequence[int], **kwargs) -> dict:
  """Greedy returns of saved params on `seeds` (`stack.evaluate_saved` with this module's policy)."""
  return stack.evaluate_saved(act_deterministic, saved, seeds, **kwargs)


def build_state(config):
  """A fresh single-seed train state of `config` (for restoring a checkpoint)."""
  return build(config, stack.stack_obs_shape(config), envs_lib.action_space_of(config))


class SACStackAgent(stack.StackAgent):
  """sac_stack over `seeds` in lockstep: every vector step of every seed goes to its replay, and each
  update it owes serves all seeds at once."""

  algo = ALGO
  build = staticmethod(build)
  update_step = staticmethod(update_step)
  act_deterministic = staticmethod(act_deterministic)
  # Its updates sample the replay from the first vector step after a resume: from an empty one,
  # the first updates would draw again and again from a handful of transitions.
  REPLAY_REQUIRED = True

  def __init__(self, config, seeds: Sequence[int], seed_exec: str):
    super().__init__(config, seeds, seed_exec)
    spec = self.runs[0].action_spec
    t = config.train
    self.replays = [framestack.StackReplay(int(t.replay_capacity), int(t.num_envs), run.vec.obs_shape, run.k,
                                           () if spec.discrete else (spec.size,),
                                           np.int32 if spec.discrete else np.float32) for run in self.runs]

  def on_reset(self, run, first_obs) -> None:
    self.replays[self.runs.index(run)].start(first_obs)

  def replay_state(self) -> list[dict]:
    return [replay.state_dict() for replay in self.replays]

  def load_replay_state(self, replays) -> None:
    for replay, r in zip(self.replays, replays):
      replay.load_state_dict(r)

  def iteration(self, state, env_steps: int):
    cfg = self.config
    n, sac = int(cfg.train.num_envs), cfg.sac
    tick0 = time.perf_counter()
    keys = [seeds_lib.actor_key(run.seed, self.host["iterations"]) for run in self.runs]
    params = self.params(state)
    steps, metrics, n_updates, act_s, update_s = 0, None, 0, 0.0, 0.0
    for _ in range(int(cfg.train.rollout_len)):
      before = env_steps + steps
      for i, (run, replay) in enumerate(zip(self.runs, self.replays)):
        if before < sac.learning_starts:
          actions = run.random_actions(n)
        else:
          tick = time.perf_counter()
          keys[i], k_act = jax.random.split(keys[i])
          actions = np.asarray(act(params[i], run.stacks, k_act))
          act_s += time.perf_counter() - tick
        res, _ = run.env_step(actions)
        replay.add(actions, res.reward, res.terminated, res.truncated, res.obs, res.final_obs, res.crashed)
      steps += n
      owed = (max(0, before + n - sac.learning_starts) // sac.update_every
              - max(0, before - sac.learning_starts) // sac.update_every)
      for _ in range(owed):
        batches = [replay.sample(run.rng, int(sac.batch)) for run, replay in zip(self.runs, self.replays)]
        tick = time.perf_counter()
        state, metrics = jax.block_until_ready(self.steps.update(state, seeds_lib.np_stack(batches)))
        update_s += time.perf_counter() - tick
      if owed:
        params = self.params(state)
      n_updates += owed
      if before + n >= cfg.train.total_steps:
        break
    self.host["iterations"] += 1
    metrics = {} if metrics is None else jax.device_get(metrics)
    out = []
    for i, replay in enumerate(self.replays):
      m = {k: float(v[i]) for k, v in metrics.items()}
      m.update({"time/act_s": act_s, "time/update_s": update_s, "sac/updates": n_updates,
                "replay/size": len(replay), "steps_per_s": steps / (time.perf_counter() - tick0)})
      out.append(m)
    return state, loop.StepOut(steps, out, [run.take_episodes() for run in self.runs])
