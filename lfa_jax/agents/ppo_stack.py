"""`ppo_stack`: PPO on k stacked frames with LFA's CNN trained end to end by the PPO loss; no VAE.

Networks: `stack.features` (LFA's Encoder on the stack, its 2D-wide head as the
feature) shared by LFA's actor and critic MLPs, in a `networks.Params` whose
decoder, predictor and Q head are None, so `networks.policy / value / sample /
log_prob` and `losses.ppo_loss` apply unchanged. The encoder is trained by the
whole PPO loss (surrogate + value + entropy) on every minibatch.

Hyperparameters are LFA's PPO ones (config.loss / config.optim / config.train):
clip 0.2, value 0.5, entropy 0.01, GAE 0.99 / 0.95, 10 epochs, minibatch 64, one
AdamW(3e-4, 0.9, 0.999, wd 1e-5) with global-norm clipping 1.0 over all params,
rewards scaled by loss.reward_scale inside the learner. Continuous actions get
the same exploration noise as LFA (train.noise_start -> noise_end, linear),
added to the policy's sample; as in LFA, logp is the density of that (unclipped)
action under the behaviour distribution N(loc, std^2 + noise^2), and the PPO loss
takes the new logp under the same noise (stored per sample).

The update is `rl.ppo.train_on_rollout`, LFA's PPO update, with the loss `stack_ppo_loss` over
all params: each minibatch's x is its frame stacks, which the encoder turns into the
policy input inside the loss.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from lfa_jax import envs as envs_lib
from lfa_jax import hardware
from lfa_jax.nets import networks as nets
from lfa_jax.rl import frozen
from lfa_jax.rl import losses
from lfa_jax.rl import ppo
from lfa_jax.rl import schedules
from lfa_jax.rl.optim import make_optimizer
from lfa_jax.rl.rollout import PPORollout
from lfa_jax.agents import actor as actor_lib
from lfa_jax.run import loop
from lfa_jax.run import plan
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.agents import stack

ALGO = "ppo_stack"


@struct.dataclass
class PPOState:
  params: nets.Params
  opt_state: Any
  key: jax.Array
  updates: jax.Array         # PPO updates (`update_step`) applied
  nonfinite_steps: jax.Array  # minibatch steps skipped for a non-finite loss or gradient


def make_spec(obs_shape, action_spec: nets.ActionSpec, config) -> nets.NetSpec:
  net = config.net
  stack.encoder_module(config, obs_shape)  # checks the shape
  return nets.NetSpec(
      obs_shape=tuple(int(s) for s in obs_shape), action=action_spec, latent_dim=int(net.latent_dim),
      channels=tuple(int(c) for c in net.channels), hidden=int(net.hidden), conv_impl=net.conv_impl,
      compute_dtype=hardware.resolve_compute_dtype(net.compute_dtype),
      use_predictor=True,  # policy_input_dim = 2 D, the feature width
      q_head=False, init_log_std=float(net.init_log_std), init_action_mean=nets.init_action_mean(net, action_spec),
      input_norm=net.input_norm)


@functools.partial(jax.jit, static_argnums=1)
def init_params(key: jax.Array, spec: nets.NetSpec) -> nets.Params:
  k_enc, k_act, k_crit = jax.random.split(key, 3)
  modules = nets.modules(spec)
  x = jnp.zeros((1, spec.policy_input_dim), jnp.float32)
  return nets.Params(
      encoder=modules["encoder"].init(k_enc, jnp.zeros((1, *spec.obs_shape), jnp.float32))["params"],
      decoder=None, predictor=None,
      actor=modules["actor"].init(k_act, x)["params"],
      critic=modules["critic"].init(k_crit, x)["params"],
      q=None, spec=spec)


def features(params: nets.Params, obs: jax.Array) -> jax.Array:
  """u8 [B, H, W, kC] -> [B, 2D]."""
  if tuple(obs.shape[1:]) != params.spec.obs_shape:
    raise ValueError(f"stacks must have shape [B, {', '.join(map(str, params.spec.obs_shape))}], got {obs.shape}")
  return stack.features(nets.modules(params.spec)["encoder"], params.encoder, obs, params.spec.input_norm)


def init_state(key: jax.Array, params: nets.Params, config) -> PPOState:
  zero = lambda: jnp.zeros((), jnp.int32)
  opt = make_optimizer(config["optim"])
  return PPOState(params=params, opt_state=opt.init(params), key=key, updates=zero(), nonfinite_steps=zero())


def build(config, obs_shape, action_space) -> PPOState:
  return build_for_spec(config, obs_shape, nets.ActionSpec.from_space(action_space))


def build_for_spec(config, obs_shape, action_spec: nets.ActionSpec) -> PPOState:
  """`build` from an ActionSpec, without an env's action space."""
  k_init, k_learner = jax.random.split(jax.random.PRNGKey(int(config.seed)))
  return init_state(k_learner, init_params(k_init, make_spec(obs_shape, action_spec, config)), config)


def stack_ppo_loss(params: nets.Params, batch: losses.PPOBatch, loss_cfg: Mapping[str, Any]):
  """losses.ppo_loss on a batch whose x is frame stacks u8 [M, H, W, kC], made the policy input by the encoder."""
  return losses.ppo_loss_from_config(params, batch._replace(x=features(params, batch.x)), loss_cfg)


def update_step(state: PPOState, rollout: PPORollout, config) -> tuple[PPOState, dict]:
  """One PPO update (`ppo.train_on_rollout` on `stack_ppo_loss`) of all params on a rollout; `config` frozen."""
  loss_cfg, train_cfg = config["loss"], config["train"]
  key, k_perm = jax.random.split(state.key)
  frac = schedules.lr_fraction(state.updates, config)
  out = ppo.train_on_rollout(lambda p, mb: stack_ppo_loss(p, mb, loss_cfg),
                             make_optimizer(config["optim"], frac),
                             state.params, state.opt_state, k_perm, rollout.x, rollout, lam=loss_cfg["lam"],
                             epochs=train_cfg["ppo_epochs"], minibatch=train_cfg["minibatch"],
                             target_kl=train_cfg["target_kl"])
  metrics = dict(out.metrics, **{"ppo/grad_norm": out.grad_norm, "nonfinite": out.skipped,
                                 "ppo/advantage_mean": jnp.mean(out.advantages),
                                 "ppo/lr": config["optim"]["lr"] * frac})
  state = state.replace(params=out.params, opt_state=out.opt_state, key=key, updates=state.updates + 1,
                        nonfinite_steps=state.nonfinite_steps + out.skipped)
  return state, metrics


def make_update(config):
  """Jitted `update(state, rollout) -> (state, metrics)` of one seed, the state donated.

  Over a seed axis: `lfa_jax.run.seeds.over_seeds(update_step, n, seed_exec)`, as the agent does.
  """
  cfg = frozen.freeze_config(config)
  return jax.jit(lambda s, b: update_step(s, b, cfg), donate_argnums=0)


def _act(params: nets.Params, obs, noise_scale, key, deterministic: bool) -> nets.ActOutput:
  x = features(params, obs)
  dist = nets.policy(params, x)
  if deterministic:
    action = nets.mode(dist)
  else:
    k_sample, k_noise = jax.random.split(key)
    action = nets.sample(dist, k_sample)
    if not dist.discrete:
      action = action + noise_scale * jax.random.normal(k_noise, action.shape)
  noise = None if deterministic or dist.discrete else noise_scale  # logp under the behaviour distribution
  return nets.ActOutput(action, nets.log_prob(dist, action, noise), nets.value(params, x))


act = jax.jit(functools.partial(_act, deterministic=False))
_act_det = jax.jit(functools.partial(_act, deterministic=True))


def act_deterministic(params: nets.Params, obs) -> jax.Array:
  return _act_det(params, obs, jnp.float32(0.0), jax.random.PRNGKey(0)).action  # the key is unused


def param_counts(params: nets.Params) -> dict:
  return nets.param_counts(params)


# ----------------------------------------------------------------------------- in the training loop

EVAL_POLICIES = stack.EVAL_POLICIES
summary_label = stack.summary_label


def check_evaluation(policy: str, video) -> None:
  """Raises UsageError for a video or a sampled policy (`stack.check_evaluation`)."""
  stack.check_evaluation("ppo_stack", policy, video)


def evaluate_saved(saved, seeds: Sequence[int], **kwargs) -> dict:
  """Greedy returns of saved params on `seeds` (`stack.evaluate_saved` with this module's policy)."""
  return stack.evaluate_saved(act_deterministic, saved, seeds, **kwargs)


rl_updates = schedules.rl_updates  # PPO updates of the run, for `lfa_jax.run.plan.estimate`


def plan_timings(config, repeats: int = 2, envs: bool = True, log=print) -> plan.Timings:
  """`lfa_jax.run.plan.measure` for ppo_stack: its PPO update and acting calls; no Stage 1, no rep updates."""
  config = hardware.resolve_config(config)
  t = config.train
  obs_shape = stack.stack_obs_shape(config)
  _, aspec = plan.obs_and_action(config)
  update = make_update(config)
  box = {"s": build_for_spec(config, obs_shape, aspec)}
  rng = np.random.default_rng(0)
  T, N = int(t.rollout_len), int(t.num_envs)
  stacks = lambda *shape: rng.integers(0, 256, (*shape, *obs_shape), dtype=np.uint8)
  ro = PPORollout(
      x=stacks(T, N), actions=plan.actions(rng, aspec, (T, N)), logp=np.full((T, N), -0.69, np.float32),
      values=rng.normal(size=(T, N)).astype(np.float32), rewards=np.ones((T, N), np.float32),
      discounts=np.full((T, N), float(config.loss.gamma), np.float32), last_value=np.zeros(N, np.float32))

  def run():
    box["s"], m = update(box["s"], ro)
    jax.block_until_ready(m)

  ppo_s = plan.median_s(run, repeats)
  log(f"  ppo_stack update, {T} x {N} rollout of {'x'.join(map(str, obs_shape))} stacks, {t.ppo_epochs} epochs x "
      f"minibatch {t.minibatch}: {1000 * ppo_s:.1f} ms")
  params = box["s"].params

  def act_ms(fn, n):
    obs = stacks(n)
    return 1000 * plan.median_s(lambda: jax.block_until_ready(fn(params, obs)), max(repeats, 10))

  key = jax.random.PRNGKey(0)
  act_train = act_ms(lambda p, o: act(p, o, np.float32(t.noise_start), key), N)
  log(f"  act, batch {N}: {act_train:.2f} ms")
  act_eval = act_ms(act_deterministic, int(config.eval.episodes))
  log(f"  act (deterministic), batch {config.eval.episodes}: {act_eval:.2f} ms")
  timings = plan.Timings(0.0, 0.0, 1000 * ppo_s, act_train, act_eval, machine=config.log.machine,
                         compute_dtype=config.net.compute_dtype)

  def measure_envs():
    actor_lib.measure_envs(config, None, None, timings, repeats)
    timings.rollout_s = timings.random_chunk_s + T * act_train / 1000  # env steps, then one acting call per step
    return f"  envs: {T * N} random steps {timings.random_chunk_s:.2f} s, env.step {timings.env_step_ms:.3f} ms"

  return plan.with_envs(timings, envs, log, measure_envs)


def build_state(config):
  """A fresh single-seed train state of `config` (for restoring a checkpoint)."""
  return build(config, stack.stack_obs_shape(config), envs_lib.action_space_of(config))


class PPOStackAgent(stack.StackAgent):
  """ppo_stack over `seeds` in lockstep: a rollout per seed, then one PPO update over the seed axis."""

  algo = ALGO
  build = staticmethod(build)
  update_step = staticmethod(update_step)
  act_deterministic = staticmethod(act_deterministic)

  def _noise(self, env_steps: int) -> jax.Array:
    t = self.config.train
    return schedules.noise_scale(env_steps, t.total_steps, t.noise_start, t.noise_end)

  def _collect(self, run: stack.StackSeed, params, noise, key) -> PPORollout:
    cfg = self.config
    t_len, n = int(cfg.train.rollout_len), int(cfg.train.num_envs)
    gamma, scale = float(cfg.loss.gamma), float(cfg.loss.reward_scale)
    spec = run.action_spec
    obs = np.zeros((t_len, n, *run.obs_shape), np.uint8)
    actions = np.zeros((t_len, n) if spec.discrete else (t_len, n, spec.size), np.int32 if spec.discrete else np.float32)
    logp, values, rewards, discounts = (np.zeros((t_len, n), np.float32) for _ in range(4))
    mask = np.ones((t_len, n), np.float32)
    for t in range(t_len):
      key, k_act = jax.random.split(key)
      out = act(params, run.stacks, noise, k_act)
      a = np.asarray(out.action)
      obs[t], actions[t], logp[t], values[t] = run.stacks, a, np.asarray(out.logp), np.asarray(out.value)
      res, final = run.env_step(a)
      cut = res.truncated & ~res.terminated
      r = res.reward * scale
      if cut.any():  # bootstrap a truncation from the value of its true final stack
        r = r + gamma * np.asarray(act(params, final, noise, k_act).value) * cut
      # A crash loses the step's transition: advantage 0 (the step before bootstraps from this
      # stack's value) and out of the loss. A truncation here would add (gamma - 1) V.
      r = np.where(res.crashed, values[t], r)
      mask[t] = ~res.crashed
      rewards[t] = r
      discounts[t] = gamma * (1.0 - (res.terminated | res.truncated | res.crashed))
    key, k_last = jax.random.split(key)
    last_value = np.asarray(act(params, run.stacks, noise, k_last).value)
    noise_std = np.full((t_len, n), 0.0 if spec.discrete else noise, np.float32)
    # The PPO rollout LFA's update reads too, its policy input x holding the stacks (u8 [T, N, H, W, kC]).
    return PPORollout(obs, actions, logp, values, rewards, discounts, last_value, noise_std, mask)

  def iteration(self, state, env_steps: int):
    tick = time.perf_counter()
    noise = self._noise(env_steps)
    rollouts = [self._collect(run, p, noise, seeds_lib.actor_key(run.seed, self.host["iterations"]))
                for run, p in zip(self.runs, self.params(state))]
    collect_s = time.perf_counter() - tick
    tick = time.perf_counter()
    state, metrics = jax.block_until_ready(self.steps.update(state, seeds_lib.np_stack(rollouts)))
    update_s = time.perf_counter() - tick
    metrics = jax.device_get(metrics)
    steps = int(np.prod(rollouts[0].rewards.shape))
    self.host["iterations"] += 1
    out = []
    for i in range(self.n):
      m = {k: float(v[i]) for k, v in metrics.items()}
      m.update({"time/collect_s": collect_s, "time/ppo_s": update_s, "noise_scale": float(noise),
                "steps_per_s": steps / (time.perf_counter() - tick + collect_s)})
      out.append(m)
    return state, loop.StepOut(steps, out, [run.take_episodes() for run in self.runs])
