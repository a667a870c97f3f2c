"""The Latent Field Agent in the training loop: Stage 1 random-data pre-training, Stage 2 joint optimisation.

Stages (`lfa_jax.run.loop`):

collect   `train.pretrain_steps` steps of a uniform random policy into each seed's replay.
pretrain  `train.pretrain_epochs` epochs of `pretrain_step` (L_VAE + L_pred, batch
          `train.pretrain_batch`, by default `train.rep_batch`) over all valid pairs;
          resumable at any batch (the epoch's order is drawn from a Generator state kept
          in the checkpoint).
joint     until `train.total_steps` (Stage 1's steps included): a rollout of
          `num_envs x rollout_len` steps per seed, added to the replay; `policy_update` on
          the latents stored at acting time; then one `representation_update` for every
          `train.rep_every` env steps of the rollout, each on a replay batch and on
          `train.policy_batch` samples of that rollout for the policy term.

Variant fixedrep skips the representation updates (the VAE and predictor stay as
pre-trained); nodp has no predictor. Variant rnn_pred trains its LSTM predictor on
replay sequences of `train.bptt` transitions instead of pairs: each update (and each
pre-training batch) takes batch // bptt sequences, so it covers about as many
transitions as the pair updates, and the LSTM carry starts from zero at each
sequence's start (truncated BPTT without stored states). The actor threads the carry
across whole episodes.

Every seed has its own envs (`run.seeds.train_env_seed`), its own `Actor` (all
share one jitted act function), replay buffer and numpy Generator, so seed s of a
multi-seed run is a run of seed s alone. The representation health figures
(`lfa_jax.agents.lfa_health`, `rep/*`) are logged at the end of Stage 1 and with every evaluation.
"""

from __future__ import annotations

import functools
import logging
import time
from typing import Optional, Sequence

import jax
import numpy as np

from lfa_jax.agents import actor as actor_lib
from lfa_jax import config as config_lib
from lfa_jax import envs as envs_lib
from lfa_jax import hardware
from lfa_jax.errors import ConfigError, UsageError
from lfa_jax.run import evaluation
from lfa_jax.run import export
from lfa_jax.run import plan
from lfa_jax.agents import lfa_health
from lfa_jax.agents import learner as learner_lib
from lfa_jax.agents import lfa_losses
from lfa_jax.nets import networks as nets
from lfa_jax.rl import frozen
from lfa_jax.rl import schedules
from lfa_jax.rl.rollout import PPORollout
from lfa_jax.data.replay import ReplayBuffer
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib

log = logging.getLogger(__name__)

ALGO = "lfa"
STAGE_COLLECT, STAGE_PRETRAIN, STAGE_JOINT = "collect", "pretrain", "joint"


def build(config, action_space) -> learner_lib.TrainState:
  """Params and a fresh train state of one seed; the PRNG streams are split by name."""
  key = jax.random.PRNGKey(int(config.seed))
  k_init, k_learner = jax.random.split(key)
  info = envs_lib.env_info(config.env_name, **envs_lib.env_options(config))
  params = nets.init(k_init, info.obs_shape, nets.ActionSpec.from_space(action_space), config)
  return learner_lib.init_state(k_learner, params, config)


def build_state(config) -> learner_lib.TrainState:
  """`build` with the action space of the config's env (for restoring a checkpoint)."""
  return build(config, envs_lib.action_space_of(config))


def check_schedule(config) -> None:
  t = config.train
  size = t.num_envs * t.rollout_len
  if size % t.minibatch:
    raise ConfigError(f"train.num_envs * train.rollout_len = {size} must be divisible by train.minibatch={t.minibatch}")
  if t.policy_batch > size:
    raise ConfigError(f"train.policy_batch={t.policy_batch} exceeds the rollout size {size}")
  batch, pairs = config_lib.pretrain_batch(config), config_lib.pretrain_pairs(config)
  if t.pretrain_epochs and t.pretrain_steps and config.variant != "rnn_pred" and batch > pairs:
    raise ConfigError(f"Stage 1's batch ({batch} pairs, train.pretrain_batch or train.rep_batch) exceeds the "
                     f"{pairs} pairs that train.pretrain_steps={t.pretrain_steps} and "
                     f"train.replay_capacity={t.replay_capacity} can hold: no pre-training update would run; "
                     f"lower the batch or raise train.pretrain_steps (and train.replay_capacity)")
  if config.variant == "rnn_pred":
    if t.bptt < 1:
      raise ConfigError(f"train.bptt must be >= 1, got {t.bptt}")
    if t.pretrain_steps // t.num_envs < t.bptt + 1:
      raise ConfigError(f"rnn_pred needs train.pretrain_steps / train.num_envs >= train.bptt + 1 = {t.bptt + 1} "
                       f"steps per env for its first sequences; got {t.pretrain_steps // t.num_envs}")


def actor_timing_metrics(timing) -> dict:
  """The metrics.jsonl entries of one rollout's actor timing (`actor.ActorRollout.timing`)."""
  return {"time/env_s": float(timing.env_s), "time/act_s": float(timing.act_s),
          "time/actor_wall_s": float(timing.wall_s), "time/learner_wait_s": float(timing.learner_wait_s),
          "time/actor_wait_s": float(timing.actor_wait_s), "actor/restarts": int(timing.restarts)}


def policy_sample_pool(crashed: np.ndarray):
  """What the policy term's rollout samples are drawn from: the flat indices of the steps not lost to a
  crash, or their number when there is no crash (so the draws are those of a crash-free run)."""
  crashed = np.asarray(crashed, bool).reshape(-1)
  return np.flatnonzero(~crashed) if crashed.any() else crashed.size


def sample_policy_rows(rng: np.random.Generator, pool, k: int) -> np.ndarray:
  """k distinct rows of `pool` (`policy_sample_pool`), with replacement only if it has fewer than k."""
  n = pool if isinstance(pool, int) else len(pool)
  return rng.choice(pool, k, replace=n < k)


def rep_batch(pairs) -> lfa_losses.RepBatch:
  """A representation batch of replay pairs (obs, actions, next_obs), every row weighted 1."""
  obs, actions, next_obs = pairs
  return lfa_losses.RepBatch(obs, actions, next_obs, np.ones(obs.shape[0], np.float32))


def policy_x(spec: nets.NetSpec, mu: np.ndarray, zhat: np.ndarray) -> np.ndarray:
  """The policy input [mu, zhat] (mu alone without a predictor), on the host."""
  return np.concatenate([mu, zhat], axis=-1) if spec.use_predictor else mu


def num_sequences(config, batch: Optional[int] = None) -> int:
  """rnn_pred: sequences per batch of `batch` transitions (train.rep_batch by default), batch // bptt, at least one."""
  batch = int(config.train.rep_batch) if batch is None else int(batch)
  return max(1, batch // int(config.train.bptt))


@functools.lru_cache(maxsize=None)
def act_fn(deterministic: bool):
  """One jitted acting function per process, shared by every seed's actor (compiled once)."""
  return learner_lib.make_act_fn(deterministic=deterministic)


# ----------------------------------------------------------------------------- evaluating saved params
# What `lfa_jax.run.export.LoadedPolicy` and `lfa_jax.run.evaluate` call for an LFA agent; each baseline
# module has the same four names (`lfa_jax.agents.stack` holds their shared code).

EVAL_POLICIES = config_lib.EVAL_POLICIES


def check_evaluation(policy: str, video) -> None:
  """Raises UsageError for a policy LFA does not act by; every LFA agent can write a video."""
  if policy not in EVAL_POLICIES:
    raise UsageError(f"policy must be one of {EVAL_POLICIES}, got {policy!r}")


def evaluate_saved(saved, seeds: Sequence[int], max_steps: int = 100_000, video: Optional[str] = None,
                   seed_set: str = "explicit", policy: str = "greedy") -> dict:
  """Returns of `saved` (an `export.LoadedPolicy`: config, params, source) on `seeds`, as a summary dict.

  `policy` 'greedy' acts on the policy's mode (argmax or mean), 'sample' samples it (keys
  fixed by the first seed), without exploration noise. `video`: an mp4 of episode 0
  (frame | reconstruction | predicted next frame).
  """
  check_evaluation(policy, video)
  recorder = export.VideoRecorder(saved.params) if video else None
  returns = evaluation.evaluate(saved.params, envs_lib.make_env_fn(saved.config), seeds,
                                act_fn(deterministic=policy == "greedy"), max_steps=max_steps,
                                on_frame=recorder.add if recorder else None, key=evaluation.episode_key(seeds))
  if recorder:
    recorder.write(video)
  return {"env": saved.config.env_name, "source": saved.source, "policy": policy, "seed_set": seed_set,
          "seeds": [int(s) for s in seeds],
          "returns": [float(r) for r in returns], "mean": float(np.mean(returns)), "std": float(np.std(returns)),
          "min": float(np.min(returns)), "max": float(np.max(returns)), "episodes": len(seeds)}


def summary_label(summary: dict) -> str:
  """How the printed evaluation line names what was evaluated: the policy."""
  return f"{summary['policy']} policy"


# ----------------------------------------------------------------------------- the run-length planner

rl_updates = schedules.rl_updates  # PPO updates of Stage 2, for `lfa_jax.run.plan.estimate`


def plan_timings(config, repeats: int = 2, envs: bool = True, log=print) -> plan.Timings:
  """`lfa_jax.run.plan.measure` for LFA: one pretrain step, representation and PPO update, and acting calls."""
  if config.variant == "rnn_pred":
    raise UsageError("the planner measures the pair variants (joint, nodp, fixedrep); rnn_pred trains on "
                     "sequences and is not covered")
  config = hardware.resolve_config(config)
  t = config.train
  obs_shape, aspec = plan.obs_and_action(config)
  params = nets.init(jax.random.PRNGKey(0), obs_shape, aspec, config)
  spec = params.spec
  learner = learner_lib.Learner(config)
  box = {"s": learner_lib.init_state(jax.random.PRNGKey(1), params, config)}
  rng = np.random.default_rng(0)
  B, P, D = int(t.rep_batch), int(t.policy_batch), spec.latent_dim
  frames = lambda n: rng.integers(0, 256, (n, *obs_shape), dtype=np.uint8)
  rep = lfa_losses.RepBatch(frames(B), plan.actions(rng, aspec, (B,)), frames(B), np.ones(B, np.float32))
  B1 = config_lib.pretrain_batch(config)  # Stage 1's batch
  pre = rep if B1 == B else lfa_losses.RepBatch(frames(B1), plan.actions(rng, aspec, (B1,)), frames(B1),
                                                np.ones(B1, np.float32))
  pol = lfa_losses.PolicyObsBatch(frames(P), rng.normal(size=(P, D)).astype(np.float32),
                                  plan.actions(rng, aspec, (P,)), np.full(P, -0.69, np.float32),
                                  rng.normal(size=P).astype(np.float32), rng.normal(size=P).astype(np.float32))

  def run(step, *args):
    box["s"], m, *_ = step(box["s"], *args)
    jax.block_until_ready(m)

  pretrain_s = plan.median_s(functools.partial(run, learner.pretrain_step, pre), repeats)
  log(f"  pretrain_step, batch {B1}: {1000 * pretrain_s:.1f} ms")
  rep_s = plan.median_s(functools.partial(run, learner.representation_update, rep, pol), repeats)
  log(f"  representation_update, batch {B} + policy batch {P}: {1000 * rep_s:.1f} ms")
  T, N = int(t.rollout_len), int(t.num_envs)
  ro = PPORollout(
      x=rng.normal(size=(T, N, spec.policy_input_dim)).astype(np.float32), actions=plan.actions(rng, aspec, (T, N)),
      logp=np.full((T, N), -0.69, np.float32), values=rng.normal(size=(T, N)).astype(np.float32),
      rewards=np.ones((T, N), np.float32), discounts=np.full((T, N), float(config.loss.gamma), np.float32),
      last_value=np.zeros(N, np.float32))
  ppo_s = plan.median_s(functools.partial(run, learner.policy_update, ro), repeats)
  log(f"  ppo_update, {T} x {N} rollout, {t.ppo_epochs} epochs x minibatch {t.minibatch}: {1000 * ppo_s:.1f} ms")
  params = box["s"].params

  def act_ms(fn, n, noise):
    obs, prev_mu, prev_a = frames(n), np.zeros((n, D), np.float32), plan.actions(rng, aspec, (n,))
    first, key = np.zeros(n, bool), jax.random.PRNGKey(0)
    call = lambda: jax.block_until_ready(fn(params, obs, prev_mu, prev_a, first, np.float32(noise), key))
    return 1000 * plan.median_s(call, max(repeats, 10))

  act = act_ms(learner.act, N, float(t.noise_start))
  log(f"  act, batch {N}: {act:.2f} ms")
  act_eval = act_ms(learner.act_deterministic, int(config.eval.episodes), 0.0)
  log(f"  act (deterministic), batch {config.eval.episodes}: {act_eval:.2f} ms")
  timings = plan.Timings(1000 * pretrain_s, 1000 * rep_s, 1000 * ppo_s, act, act_eval,
                         machine=config.log.machine, compute_dtype=config.net.compute_dtype)

  def measure_envs():
    actor_lib.measure_envs(config, learner, params, timings, repeats)
    return (f"  Actor: {T * N} random steps {timings.random_chunk_s:.2f} s, a policy rollout "
            f"{timings.rollout_s:.2f} s, env.step {timings.env_step_ms:.3f} ms")

  return plan.with_envs(timings, envs, log, measure_envs)


def ppo_rollout(config, spec: nets.NetSpec, rollout: actor_lib.ActorRollout) -> PPORollout:
  """The learner's view of a rollout: the stored latents as policy input, GAE inputs with scaled rewards."""
  gae_in = actor_lib.rollout_targets(rollout._replace(rewards=rollout.rewards * float(config.loss.reward_scale)),
                                     config.loss.gamma)
  return PPORollout(
      x=policy_x(spec, rollout.mu, rollout.zhat), actions=rollout.actions, logp=rollout.logp,
      values=rollout.values, rewards=gae_in.rewards, discounts=gae_in.discounts, last_value=rollout.last_value,
      noise_std=rollout.noise_std, mask=gae_in.mask)


class SeedHost:
  """What one seed owns on the host: config, envs + actor, replay, numpy Generator, health monitor."""

  def __init__(self, config, act):
    self.config = config
    self.seed = int(config.seed)
    t = config.train
    env_fn = envs_lib.make_env_fn(config)
    env_fns = [functools.partial(env_fn, seeds_lib.train_env_seed(config, i)) for i in range(t.num_envs)]
    self.actor = actor_lib.Actor(
        env_fns, act, t.rollout_len, num_workers=t.env_workers, seed=self.seed,
        mode=t.actor_mode, latent_dim=config.net.latent_dim, carry_dim=nets.carry_dim(config))
    self.eval_env_fn = env_fn
    self.health = lfa_health.Monitor(config, env_fn)
    self.policy_batch = None  # the last representation update's policy-term samples, for rep/grad_norm/*
    self.replay = ReplayBuffer(t.replay_capacity)
    self.rng = seeds_lib.host_rng(self.seed)
    self.recurrent = config.variant == "rnn_pred"
    # Stage 1 bookkeeping of this seed's current pre-training epoch (resumable mid-epoch).
    self.host = {"pretrain_epoch_rng": None, "pretrain_sums": {}, "pretrain_n": 0}

  def replay_batch(self, rng: Optional[np.random.Generator] = None) -> lfa_losses.RepBatch | lfa_losses.SeqRepBatch:
    """One representation batch: pairs, or sequences of train.bptt transitions for rnn_pred."""
    t = self.config.train
    rng = self.rng if rng is None else rng
    if self.recurrent:
      return lfa_losses.SeqRepBatch(*self.replay.sample_sequences(rng, num_sequences(self.config), t.bptt))
    return rep_batch(self.replay.sample(rng, t.rep_batch))

  def epoch_batches(self):
    """The pre-training batches of one epoch over the replay (pairs, or sequences for rnn_pred)."""
    t = self.config.train
    batch = config_lib.pretrain_batch(self.config)
    if self.recurrent:
      for seqs in self.replay.iterate_sequence_epoch(self.rng, num_sequences(self.config, batch), t.bptt):
        yield lfa_losses.SeqRepBatch(*seqs)
    else:
      for pairs in self.replay.iterate_epoch(self.rng, batch):
        yield rep_batch(pairs)

  def health_metrics(self, step: int, params: nets.Params) -> dict:
    """The `rep/*` figures of `params`; the gradient-norm batch is drawn apart from the training stream."""
    if not self.health.enabled:
      return {}
    batch = self.replay_batch(np.random.default_rng([self.seed, int(step)])) if self.replay.num_valid_pairs else None
    return self.health(params, batch, self.policy_batch, jax.random.PRNGKey(self.seed))

  def close(self) -> None:
    self.actor.close()


class LFASteps(seeds_lib.SeedSteps):
  """LFA's three update steps over the seed axis, the config frozen into each (`frozen.freeze_config`)."""

  def __init__(self, n: int, seed_exec: str, config):
    super().__init__(n, seed_exec)
    cfg = frozen.freeze_config(config)
    self.pretrain_step = self.step(lambda s, b: learner_lib.rep_step(s, b, None, cfg))
    self.representation_update = self.step(lambda s, b, p: learner_lib.rep_step(s, b, p, cfg))
    self.policy_update = self.step(lambda s, r: learner_lib.policy_step(s, r, cfg))


class LFAAgent:
  """LFA over `seeds` in lockstep (the `lfa_jax.run.loop.Agent` interface)."""

  algo = ALGO

  def __init__(self, config, seeds: Sequence[int], seed_exec: str):
    if config.get("algo", ALGO) != ALGO:
      raise ValueError(f"the {ALGO} agent trains algo {ALGO!r}, the config says {config.algo!r}")
    check_schedule(config)
    self.config = config
    self.configs = [seeds_lib.seed_config(config, s) for s in seeds]
    self.n = len(self.configs)
    self.steps = LFASteps(self.n, seed_exec, config)
    self.act_eval = act_fn(config.eval.get("policy", "greedy") == "greedy")
    self.runs: list[SeedHost] = []
    try:
      for c in self.configs:
        self.runs.append(SeedHost(c, act_fn(False)))
    except BaseException:
      self.close()
      raise
    self.host = {"pretrain_epoch": 0, "pretrain_batch": 0, "pretrain_updates": 0, "pretrain_epoch_s": 0.0,
                 "rollouts": 0}
    self.spec: Optional[nets.NetSpec] = None
    self._epoch = None  # the current pre-training epoch's batch iterators, once started
    self._handed = False  # pipelined actors hold the current params

  # -- the interface ------------------------------------------------------------------

  def init_state(self) -> learner_lib.TrainState:
    space = self.runs[0].actor.vec.single_action_space
    state = seeds_lib.stack([build(c, space) for c in self.configs])
    self.spec = state.params.spec
    return state

  def stages(self) -> list[loop.Stage]:
    t, log_cfg = self.config.train, self.config.log
    return [
        loop.Stage(STAGE_COLLECT, self._collect, lambda steps: steps >= t.pretrain_steps,
                   save_every=int(log_cfg.checkpoint_every), replay_required=True),
        loop.Stage(STAGE_PRETRAIN, self._pretrain, lambda _: self.host["pretrain_epoch"] >= t.pretrain_epochs,
                   save_every=int(log_cfg.get("pretrain_checkpoint_every", 0)),
                   progress=lambda: int(self.host["pretrain_updates"]), finish=self._health, replay_required=True),
        loop.Stage(STAGE_JOINT, self._joint, lambda steps: steps >= t.total_steps,
                   save_every=int(log_cfg.checkpoint_every), evaluates=True),
    ]

  def params(self, state) -> list:
    return seeds_lib.unstack(state.params, self.n)

  def evaluate(self, state, seed_set: str = "select") -> list[np.ndarray]:
    """Each seed's returns on `seed_set`, acting by `eval.policy`; 'sample' draws with the keys that
    `bin/evaluate.py --policy sample` uses on the same episode seeds, so the two agree."""
    returns = []
    for run, p in zip(self.runs, self.params(state)):
      seeds = evaluation.env_seeds(run.config, seed_set)
      returns.append(evaluation.evaluate(p, run.eval_env_fn, seeds, self.act_eval, key=evaluation.episode_key(seeds)))
    return returns

  def on_evaluate(self, state, env_steps: int) -> list[dict]:
    return self._health(state, env_steps)

  def _health(self, state, env_steps: int) -> list[dict]:
    return [run.health_metrics(env_steps, p) for run, p in zip(self.runs, self.params(state))]

  def state_dict(self) -> dict:
    self._book_epoch_time()
    per_seed = [dict(run.host, rng=run.rng.bit_generator.state) for run in self.runs]
    return {"shared": dict(self.host), "per_seed": per_seed}

  def load_state_dict(self, state: dict) -> None:
    self.host.update(state["shared"])
    for run, h in zip(self.runs, state["per_seed"]):
      h = dict(h)
      run.rng.bit_generator.state = h.pop("rng")
      run.host.update(h)

  def replay_state(self) -> list[dict]:
    return [run.replay.state_dict() for run in self.runs]

  def load_replay_state(self, replays: Sequence[dict]) -> None:
    for run, r in zip(self.runs, replays):
      run.replay.load_state_dict(r)

  def regenerate_replay(self, env_steps: int) -> Optional[list[dict]]:
    """Stage 1's random frames of the first `env_steps` steps, collected again in the same chunks.

    Only a fresh agent (the one the loop builds to resume) and only while the replay holds
    nothing but that collection (env_steps <= train.pretrain_steps, before Stage 2's first
    rollout): its actors and envs start from the seeds as the run's did, so a deterministic
    env gives the same frames. None otherwise.
    """
    t = self.config.train
    if env_steps > t.pretrain_steps or self.host["rollouts"] or any(len(run.replay) for run in self.runs):
      return None
    done = 0
    while done < env_steps:
      _, out = self._collect(None, done)
      done += out.steps
    if done != env_steps:  # collected in other chunks than these: not the run's data
      self.load_replay_state([{} for _ in self.runs])
      return None
    return self.replay_state()

  def close(self) -> None:
    for run in self.runs:
      try:
        run.close()
      except Exception:  # close every seed's envs even if one fails
        log.exception("closing seed %d", run.seed)

  # -- stage 1 ------------------------------------------------------------------------

  def _collect(self, state, env_steps: int):
    t = self.config.train
    n = min(t.num_envs * t.rollout_len, t.pretrain_steps - env_steps)
    steps, episodes = 0, []
    for run in self.runs:
      data = run.actor.collect_random(n)
      run.replay.add(data.obs, data.actions, data.is_first)
      steps = int(np.prod(data.rewards.shape))
      episodes.append(data.episodes())
    return state, loop.StepOut(steps, [{} for _ in self.runs], episodes)

  def _start_epoch(self) -> None:
    """Starts the epoch's batch iterators; a resumed epoch rewinds each seed's Generator to the state that
    drew its order and skips the batches already done, so the rest of it is that of an uninterrupted run."""
    done = int(self.host["pretrain_batch"])
    for run in self.runs:
      if not done:
        run.host.update(pretrain_epoch_rng=run.rng.bit_generator.state, pretrain_sums={}, pretrain_n=0)
      else:
        run.rng.bit_generator.state = run.host["pretrain_epoch_rng"]
    if not done:
      self.host["pretrain_epoch_s"] = 0.0
    self._epoch = [run.epoch_batches() for run in self.runs]
    self._last = [None] * self.n
    for _ in range(done):
      self._next_batches()
    self._tick = time.perf_counter()

  def _next_batches(self):
    """The next lockstep batch of every seed ([S, ...]) and which seeds still had one."""
    active = np.zeros(self.n, bool)
    for i, it in enumerate(self._epoch):
      batch = next(it, None)
      if batch is not None:
        self._last[i], active[i] = batch, True
    if active.any() and any(b is None for b in self._last):
      raise RuntimeError("a seed's replay has no full pre-training batch; raise train.pretrain_steps")
    return active

  def _book_epoch_time(self) -> None:
    if self._epoch is not None:
      now = time.perf_counter()
      self.host["pretrain_epoch_s"] += now - self._tick
      self._tick = now

  def _pretrain(self, state, env_steps: int):
    if self._epoch is None:
      self._start_epoch()
    active = self._next_batches()
    if not active.any():
      return state, loop.StepOut(0, self._finish_epoch())
    state, m = self.steps.pretrain_step(state, seeds_lib.np_stack(self._last), active=active)
    m = jax.device_get(m)
    for i in np.flatnonzero(active):
      h = self.runs[i].host
      for k, v in m.items():
        h["pretrain_sums"][k] = h["pretrain_sums"].get(k, 0.0) + float(v[i])
      h["pretrain_n"] += 1
    self.host["pretrain_batch"] += 1
    self.host["pretrain_updates"] += 1
    return state, loop.StepOut(0, [{} for _ in self.runs])

  def _finish_epoch(self) -> list[dict]:
    self._book_epoch_time()
    self._epoch = None
    host = self.host
    host["pretrain_epoch"] += 1
    out = []
    for run in self.runs:
      h = run.host
      summary = {k: v / max(h["pretrain_n"], 1) for k, v in h["pretrain_sums"].items()}
      summary.update({"pretrain/epoch": host["pretrain_epoch"], "pretrain/epoch_s": host["pretrain_epoch_s"],
                      "pretrain/updates": host["pretrain_updates"]})
      out.append({f"pretrain/{k}" if "/" not in k else k: v for k, v in summary.items()})
      h.update(pretrain_epoch_rng=None, pretrain_sums={}, pretrain_n=0)
    host.update(pretrain_batch=0, pretrain_epoch_s=0.0)
    return out

  # -- stage 2 ------------------------------------------------------------------------

  def _noise(self, env_steps: int) -> jax.Array:
    t = self.config.train
    return schedules.noise_scale(env_steps, t.total_steps, t.noise_start, t.noise_end)

  def _hand_params(self, state, env_steps: int) -> None:
    for run, params in zip(self.runs, self.params(state)):
      run.actor.update_params(params, self._noise(env_steps), seeds_lib.actor_key(run.seed, self.host["rollouts"]))

  def _joint(self, state, env_steps: int):
    cfg = self.config
    total = int(cfg.train.total_steps)
    pipelined = cfg.train.actor_mode == "pipelined"
    tick = time.perf_counter()
    if pipelined:
      if not self._handed:
        self._hand_params(state, env_steps)
      rollouts = [run.actor.get() for run in self.runs]
    else:
      noise, rollouts = self._noise(env_steps), []
      for run, params in zip(self.runs, self.params(state)):
        rollouts.append(run.actor.collect(params, noise, seeds_lib.actor_key(run.seed, self.host["rollouts"])))
    for run, r in zip(self.runs, rollouts):
      run.replay.add(*r.replay_inputs())  # the actions as executed (clipped)
    state, ms = self._learn(state, rollouts, env_steps)
    size = int(np.prod(rollouts[0].rewards.shape))
    after = env_steps + size
    self.host["rollouts"] += 1
    self._handed = False
    if pipelined and after < total:
      self._hand_params(state, after)
      self._handed = True
    sps = size * self.n / (time.perf_counter() - tick)
    for m in ms:
      m.update({"noise_scale": float(self._noise(after)), "steps_per_s": sps / self.n})
      if self.n > 1:
        m["steps_per_s_all_seeds"] = sps
    return state, loop.StepOut(size, ms, [r.episodes() for r in rollouts])

  def _learn(self, state, rollouts: list, env_steps: int):
    """PPO on each rollout's stored latents, then the representation updates it is owed."""
    cfg = self.config
    ro = seeds_lib.np_stack([ppo_rollout(run.config, self.spec, r) for run, r in zip(self.runs, rollouts)])
    tick = time.perf_counter()
    state, ppo_metrics, (adv, ret) = self.steps.policy_update(state, ro)
    jax.block_until_ready(ppo_metrics)
    ppo_s = time.perf_counter() - tick
    size = int(np.prod(rollouts[0].rewards.shape))
    every = int(cfg.train.rep_every)
    n_rep = 0 if cfg.variant == "fixedrep" else (env_steps + size) // every - env_steps // every
    rep_metrics = {}
    tick = time.perf_counter()
    if n_rep:
      adv, ret = np.asarray(adv), np.asarray(ret)
      flat = lambda a: np.asarray(a).reshape(size, *np.shape(a)[2:])
      flats = [(lfa_losses.PolicyObsBatch(flat(r.obs), flat(r.zhat), flat(r.actions), flat(r.logp), flat(adv[i]),
                                          flat(ret[i]), flat(r.noise_std)), policy_sample_pool(r.crashed))
               for i, r in enumerate(rollouts)]
      for _ in range(n_rep):
        batches, pbs = [], []
        for run, (rows, pool) in zip(self.runs, flats):
          idx = sample_policy_rows(run.rng, pool, cfg.train.policy_batch)
          run.policy_batch = jax.tree_util.tree_map(lambda a: a[idx], rows)
          pbs.append(run.policy_batch)
          batches.append(run.replay_batch())
        state, rep_metrics = self.steps.representation_update(state, seeds_lib.np_stack(batches),
                                                              seeds_lib.np_stack(pbs))
      jax.block_until_ready(rep_metrics)
    rep_s = time.perf_counter() - tick
    ppo_metrics, rep_metrics = jax.device_get(ppo_metrics), jax.device_get(rep_metrics)
    out = []
    for i, r in enumerate(rollouts):
      m = {k: float(v[i]) for k, v in {**ppo_metrics, **rep_metrics}.items()}
      m.update({"time/ppo_s": ppo_s, "time/rep_s": rep_s, "time/rep_updates": n_rep},
               **actor_timing_metrics(r.timing))
      out.append(m)
    return state, out
