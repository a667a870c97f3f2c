"""The training procedure of SPEC: Stage 1 random-data pre-training, Stage 2 joint optimisation.

`train(config, workdir)` runs (or resumes) one experiment:

Stage 1. Collect `train.pretrain_steps` steps with a uniform random policy into
  the replay buffer, then `train.pretrain_epochs` epochs of `pretrain_step`
  (L_VAE + L_pred, batch `train.rep_batch`) over all valid pairs.
Stage 2. Until `train.total_steps` (Stage 1's steps included): collect a rollout
  of `num_envs x rollout_len` steps, add it to the replay, run `ppo_update` on
  the latents stored at acting time, then one `representation_update` for every
  `train.rep_every` environment steps of the rollout, each on a replay batch and
  on `train.policy_batch` samples of that rollout for the policy term.
  Variant fixedrep skips the representation updates (the VAE and predictor stay
  as pre-trained); nodp has no predictor. Variant rnn_pred trains its LSTM
  predictor on replay sequences of `train.bptt` transitions instead of pairs:
  each update (and each pre-training batch) takes rep_batch // bptt sequences, so
  it covers about rep_batch transitions like the pair updates, and the LSTM
  carry starts from zero at each sequence's start (truncated BPTT without stored
  states). The actor threads the carry across whole episodes.

Every `eval.every` steps: `eval.episodes` deterministic episodes on environments
seeded apart from training. Every `log.checkpoint_every` steps, at the end of each
stage and on SIGINT / SIGTERM: an atomic checkpoint (train state, host counters,
numpy RNG state and the replay buffer). Resuming restores all of it; the
environments start new episodes (an episode cut by the stop is not counted).
"""

from __future__ import annotations

import functools
import logging
import signal
import time
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from lfa_jax import actor as actor_lib
from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import config as config_lib
from lfa_jax import envs as envs_lib
from lfa_jax import evaluation
from lfa_jax import health as health_lib
from lfa_jax import hardware
from lfa_jax import learner as learner_lib
from lfa_jax import losses
from lfa_jax import metrics as metrics_lib
from lfa_jax import networks as nets
from lfa_jax.replay import ReplayBuffer

log = logging.getLogger(__name__)

STAGE_COLLECT, STAGE_PRETRAIN, STAGE_JOINT = "collect", "pretrain", "joint"


def env_options(config) -> dict:
  opts = {"frame_skip": int(config.env.frame_skip), "image_size": int(config.env.image_size)}
  if config.env.noop:
    opts["noop"] = True
  if config.env.episode_timeout:
    opts["episode_timeout"] = int(config.env.episode_timeout)
  return opts


def train_env_seed(config, i: int) -> int:
  return int(config.seed) * 1000 + i


def eval_env_seeds(config) -> list[int]:
  """The eval.episodes seeds of the in-training evaluations, which choose the best checkpoint ('select')."""
  return evaluation.env_seeds(config, "select")


def make_env_fn(config):
  """`env_fn(seed) -> env` for this config (picklable)."""
  return functools.partial(_make_env, config.env_name, env_options(config))


def _make_env(name, opts, seed):
  return envs_lib.make_env(name, seed=seed, **opts)


def build(config, action_space):
  """Params and a fresh train state for `config`; the PRNG streams are split by name."""
  key = jax.random.PRNGKey(int(config.seed))
  k_init, k_learner = jax.random.split(key)
  info = envs_lib.env_info(config.env_name, **env_options(config))
  params = nets.init(k_init, info.obs_shape, nets.ActionSpec.from_space(action_space), config)
  return learner_lib.init_state(k_learner, params, config)


def _check_schedule(config) -> None:
  if config.get("algo", "lfa") != "lfa":
    raise ValueError(f"algo {config.algo!r} is a frame-stack baseline: train it with lfa_jax.baselines.train "
                     f"(bin/train.py dispatches on config.algo)")
  t = config.train
  size = t.num_envs * t.rollout_len
  if size % t.minibatch:
    raise ValueError(f"train.num_envs * train.rollout_len = {size} must be divisible by train.minibatch={t.minibatch}")
  if t.policy_batch > size:
    raise ValueError(f"train.policy_batch={t.policy_batch} exceeds the rollout size {size}")
  if config.variant == "rnn_pred":
    if t.bptt < 1:
      raise ValueError(f"train.bptt must be >= 1, got {t.bptt}")
    if t.pretrain_steps // t.num_envs < t.bptt + 1:
      raise ValueError(f"rnn_pred needs train.pretrain_steps / train.num_envs >= train.bptt + 1 = {t.bptt + 1} "
                       f"steps per env for its first sequences; got {t.pretrain_steps // t.num_envs}")


class _StopFlag:
  """Set by SIGINT / SIGTERM; the loop saves a checkpoint and returns."""

  def __init__(self):
    self.set = False
    self._old = {}

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      try:
        self._old[sig] = signal.signal(sig, self._handle)
      except ValueError:  # not the main thread
        pass
    return self

  def _handle(self, signum, frame):
    log.warning("signal %d: saving a checkpoint and stopping", signum)
    self.set = True

  def __exit__(self, *exc):
    for sig, old in self._old.items():
      signal.signal(sig, old)


def actor_timing_metrics(timing) -> dict:
  """The metrics.jsonl entries of one rollout's actor timing (`actor.Rollout.timing`)."""
  return {"time/env_s": float(timing.env_s), "time/act_s": float(timing.act_s),
          "time/actor_wall_s": float(timing.wall_s), "time/learner_wait_s": float(timing.learner_wait_s),
          "time/actor_wait_s": float(timing.actor_wait_s), "actor/restarts": int(timing.restarts)}


def _policy_x(spec: nets.NetSpec, mu: np.ndarray, zhat: np.ndarray) -> np.ndarray:
  return np.concatenate([mu, zhat], axis=-1) if spec.use_predictor else mu


def policy_sample_pool(crashed: np.ndarray):
  """What the policy term's rollout samples are drawn from: the flat indices of the steps not lost to a
  crash, or their number when there is no crash (so the draws are those of a crash-free run)."""
  crashed = np.asarray(crashed, bool).reshape(-1)
  return np.flatnonzero(~crashed) if crashed.any() else crashed.size


def sample_policy_rows(rng: np.random.Generator, pool, k: int) -> np.ndarray:
  """k distinct rows of `pool` (`policy_sample_pool`), with replacement only if it has fewer than k."""
  n = pool if isinstance(pool, int) else len(pool)
  return rng.choice(pool, k, replace=n < k)


def _rep_batch(pairs) -> losses.RepBatch:
  obs, actions, next_obs = pairs
  return losses.RepBatch(obs, actions, next_obs, np.ones(obs.shape[0], np.float32))


def num_sequences(config) -> int:
  """rnn_pred: sequences per representation batch, rep_batch // bptt (at least one)."""
  return max(1, int(config.train.rep_batch) // int(config.train.bptt))


def pretrain_host() -> dict:
  """The host counters of Stage 1's pre-training that let a checkpoint resume it mid-epoch."""
  return {"pretrain_updates": 0,  # pre-training updates applied, over all epochs
          "pretrain_batch": 0,  # batches of the current epoch done (0: it has not started)
          "pretrain_epoch_rng": None,  # the numpy Generator state that draws the current epoch's order
          "pretrain_sums": {},  # sums of the current epoch's update metrics so far
          "pretrain_epoch_s": 0.0}  # seconds spent in the current epoch so far


class PretrainEpoch:
  """One pre-training epoch, resumable at any batch through the host counters of `pretrain_host`.

  At the epoch's start it records the Generator state that draws the batch order; a
  resumed epoch rewinds the Generator to it and skips the batches already done, so the
  rest of the epoch (and the Generator after it) is that of an uninterrupted run.
  """

  def __init__(self, host: dict, rng: np.random.Generator):
    self.host = host
    if not host["pretrain_batch"]:
      host.update(pretrain_epoch_rng=rng.bit_generator.state, pretrain_sums={}, pretrain_epoch_s=0.0)
    else:
      rng.bit_generator.state = host["pretrain_epoch_rng"]
    self._tick = time.perf_counter()

  def batches(self, iterator):
    """The batches of `iterator` (the epoch's, drawn from the rewound Generator) not done yet."""
    done = int(self.host["pretrain_batch"])
    for i, batch in enumerate(iterator):
      if i >= done:
        yield batch

  def add(self, metrics) -> None:
    """Books one update's metrics (host scalars)."""
    sums = self.host["pretrain_sums"]
    for k, v in metrics.items():
      sums[k] = sums.get(k, 0.0) + float(v)
    self.host["pretrain_batch"] += 1
    self.host["pretrain_updates"] += 1

  def pause(self) -> None:
    """Books the epoch's time so far (before a checkpoint)."""
    now = time.perf_counter()
    self.host["pretrain_epoch_s"] += now - self._tick
    self._tick = now

  def finish(self) -> dict:
    """The finished epoch's mean metrics, number, seconds and update count; resets the counters."""
    self.pause()
    n = max(int(self.host["pretrain_batch"]), 1)
    out = {k: v / n for k, v in self.host["pretrain_sums"].items()}
    out.update({"pretrain/epoch": self.host["pretrain_epoch"], "pretrain/epoch_s": self.host["pretrain_epoch_s"],
                "pretrain/updates": self.host["pretrain_updates"]})
    self.host.update(pretrain_batch=0, pretrain_sums={}, pretrain_epoch_s=0.0, pretrain_epoch_rng=None)
    return out


class Trainer:
  """Owns the envs, replay, learner, logs and checkpoints of one workdir."""

  def __init__(self, config, workdir: str, progress: bool = True):
    config_lib.validate(config)
    _check_schedule(config)
    config = hardware.resolve_config(config, workdir)  # before the networks and config.json
    self.config = config
    self.workdir = Path(workdir)
    self.progress = progress
    # Nothing is written to the workdir until the envs and networks are built: a start that
    # fails there (unknown env, bad image size) leaves the workdir as it was.
    ckpt_lib.check_config(self.workdir, config)
    t = config.train
    env_fn = make_env_fn(config)
    env_fns = [functools.partial(env_fn, train_env_seed(config, i)) for i in range(t.num_envs)]
    self.learner = learner_lib.Learner(config)
    self.actor = actor_lib.Actor(
        env_fns, self.learner.act, t.rollout_len, num_workers=t.env_workers, seed=int(config.seed),
        mode=t.actor_mode, latent_dim=config.net.latent_dim, carry_dim=nets.carry_dim(config))
    self.checkpointer = None
    try:
      self.state = build(config, self.actor.vec.single_action_space)
      self.spec = self.state.params.spec
      self.replay = ReplayBuffer(t.replay_capacity)
      ckpt_lib.check_writable(self.workdir, self.workdir / ckpt_lib.CHECKPOINT_DIR)
      ckpt_lib.write_config(self.workdir, config)
      self.checkpointer = ckpt_lib.Checkpointer(self.workdir, keep=config.log.keep)
      self.host = {"env_steps": 0, "stage": STAGE_COLLECT, "pretrain_epoch": 0, "rollouts": 0,
                   "episodes": 0, "wall_s": 0.0, "best_eval": None, "last_eval": None, "last_eval_step": 0,
                   "rng": None, "saves": 0, **pretrain_host()}
      self.rng = np.random.default_rng(int(config.seed) + 7919)
      restored = self.checkpointer.restore_intact(self.state)  # falls back past corrupt checkpoints
    except BaseException:
      self.actor.close()
      if self.checkpointer is not None:
        self.checkpointer.close()
      raise
    resume = None
    if restored is not None:
      resume, self.state, host, replay = restored
      self.host.update(host)
      self.rng.bit_generator.state = host["rng"]
      if replay is not None:
        self.replay.load_state_dict(replay)
      log.info("resumed %s from checkpoint %d at env step %d (stage %s)", workdir, resume, self.env_steps,
               self.host["stage"])
    self.metrics = metrics_lib.MetricsWriter(
        self.workdir, config.log.tensorboard, resume_step=None if resume is None else self.env_steps,
        resume_records=None if resume is None else self.host.get("metrics_records"))
    self.eval_env_fn = env_fn
    self.health = health_lib.Monitor(config, env_fn)
    self._policy_batch = None  # the last representation update's policy-term samples, for rep/grad_norm/*
    self.resumed_from = resume
    self._last_ckpt_step = self.host["env_steps"]
    self._start = time.perf_counter()
    self._wall0 = float(self.host["wall_s"])

  # -- bookkeeping ------------------------------------------------------------------

  @property
  def env_steps(self) -> int:
    return int(self.host["env_steps"])

  def wall_s(self) -> float:
    return self._wall0 + time.perf_counter() - self._start

  def save(self, eval_return: Optional[float] = None) -> None:
    self.host["wall_s"] = self.wall_s()
    self.host["rng"] = self.rng.bit_generator.state
    replay = self.replay.state_dict() if self.config.log.save_replay else None
    # Checkpoints are numbered by save, not by env step: the end of Stage 1's collection
    # and the end of its pre-training share an env step. host["env_steps"] has the step.
    self.host["saves"] += 1
    self.host["metrics_records"] = self.metrics.count  # the exact cut-back of metrics.jsonl on resume
    self.checkpointer.save(self.host["saves"], self.state, self.host, replay, eval_return)
    self._last_ckpt_step = self.env_steps

  def evaluate(self) -> float:
    returns = evaluation.evaluate(self.state.params, self.eval_env_fn, eval_env_seeds(self.config),
                                  self.learner.act_deterministic)
    self.host["last_eval_step"] = self.env_steps
    mean = evaluation.record(self.host, self.metrics, self.env_steps, returns, self.wall_s())
    self.log_health()
    return mean

  def log_health(self) -> None:
    """Books the representation-health figures (`rep/*`, lfa_jax.health) of the current params."""
    self.health.record(self.metrics, self.env_steps, self.state.params, self._health_batch, self._policy_batch)

  def _health_batch(self, rng: np.random.Generator):
    return self._replay_batch(rng) if self.replay.num_valid_pairs else None

  def _log_episodes(self, rollout) -> list:
    episodes = rollout.episodes()
    self.host["episodes"] += len(episodes)
    if episodes:
      rets = np.array([e[0] for e in episodes])
      lens = np.array([e[1] for e in episodes])
      self.metrics.write(self.env_steps, {"train/episode_return": float(rets.mean()),
                                          "train/episode_length": float(lens.mean()),
                                          "train/episodes": len(episodes)})
    return episodes

  # -- replay batches ---------------------------------------------------------------

  def _replay_batch(self, rng: Optional[np.random.Generator] = None) -> losses.RepBatch | losses.SeqRepBatch:
    """One representation batch: pairs, or sequences of train.bptt transitions for rnn_pred."""
    t = self.config.train
    rng = self.rng if rng is None else rng
    if self.spec.recurrent:
      return losses.SeqRepBatch(*self.replay.sample_sequences(rng, num_sequences(self.config), t.bptt))
    return _rep_batch(self.replay.sample(rng, t.rep_batch))

  def _epoch_batches(self):
    """The pre-training batches of one epoch over the replay (pairs, or sequences for rnn_pred)."""
    t = self.config.train
    if self.spec.recurrent:
      for seqs in self.replay.iterate_sequence_epoch(self.rng, num_sequences(self.config), t.bptt):
        yield losses.SeqRepBatch(*seqs)
    else:
      for pairs in self.replay.iterate_epoch(self.rng, t.rep_batch):
        yield _rep_batch(pairs)

  # -- stage 1 ----------------------------------------------------------------------

  def _stage1(self, stop: _StopFlag, bar) -> None:
    t = self.config.train
    chunk = t.num_envs * t.rollout_len
    while self.host["stage"] == STAGE_COLLECT:
      if self.env_steps >= t.pretrain_steps or stop.set:
        break
      data = self.actor.collect_random(min(chunk, t.pretrain_steps - self.env_steps))
      self.replay.add(data.obs, data.actions, data.is_first)
      steps = int(np.prod(data.rewards.shape))
      self.host["env_steps"] += steps
      self._log_episodes(data)
      bar.update(steps)
      if self.env_steps < t.pretrain_steps and self.env_steps - self._last_ckpt_step >= self.config.log.checkpoint_every:
        self.save()
    if stop.set:
      return
    if self.host["stage"] == STAGE_COLLECT:
      self.host["stage"] = STAGE_PRETRAIN
      self.save()
    every = int(self.config.log.get("pretrain_checkpoint_every", 0))
    while self.host["pretrain_epoch"] < t.pretrain_epochs and not stop.set:
      epoch = PretrainEpoch(self.host, self.rng)
      for batch in epoch.batches(self._epoch_batches()):
        self.state, m = self.learner.pretrain_step(self.state, batch)
        epoch.add(jax.device_get(m))
        if stop.set:
          break  # the stop checkpoint resumes this epoch at its next batch
        if every and self.host["pretrain_updates"] % every == 0:
          epoch.pause()
          self.save()
      if stop.set:
        epoch.pause()
        break
      self.host["pretrain_epoch"] += 1
      summary = epoch.finish()
      self.metrics.write(self.env_steps, {f"pretrain/{k}" if "/" not in k else k: v for k, v in summary.items()})
      bar.set_postfix_str(f"pretrain epoch {self.host['pretrain_epoch']}/{t.pretrain_epochs}")
    if not stop.set:
      self.host["stage"] = STAGE_JOINT
      self.log_health()  # the representation as Stage 1 leaves it
      self.save()

  # -- stage 2 ----------------------------------------------------------------------

  def _learn(self, rollout) -> dict:
    """PPO on the rollout's stored latents, then the representation updates it is owed."""
    cfg = self.config
    scale = float(cfg.loss.reward_scale)
    gae_in = actor_lib.rollout_targets(rollout._replace(rewards=rollout.rewards * scale), cfg.loss.gamma)
    ro = learner_lib.Rollout(
        x=_policy_x(self.spec, rollout.mu, rollout.zhat), actions=rollout.actions, logp=rollout.logp,
        values=rollout.values, rewards=gae_in.rewards, discounts=gae_in.discounts, last_value=rollout.last_value,
        noise_std=rollout.noise_std, mask=gae_in.mask)
    tick = time.perf_counter()
    self.state, ppo_metrics, (adv, ret) = self.learner.ppo_update(self.state, ro)
    jax.block_until_ready(ppo_metrics)
    ppo_s = time.perf_counter() - tick
    before = self.env_steps
    size = int(np.prod(rollout.rewards.shape))
    n_rep = 0 if cfg.variant == "fixedrep" else (before + size) // cfg.train.rep_every - before // cfg.train.rep_every
    rep_metrics = {}
    tick = time.perf_counter()
    if n_rep:
      flat = lambda a: np.asarray(a).reshape(size, *np.shape(a)[2:])
      obs, zhat, actions, logp = flat(rollout.obs), flat(rollout.zhat), flat(rollout.actions), flat(rollout.logp)
      adv, ret, noise = flat(adv), flat(ret), flat(rollout.noise_std)
      pool = policy_sample_pool(rollout.crashed)
      for _ in range(n_rep):
        idx = sample_policy_rows(self.rng, pool, cfg.train.policy_batch)
        pb = losses.PolicyObsBatch(obs[idx], zhat[idx], actions[idx], logp[idx], adv[idx], ret[idx], noise[idx])
        self.state, rep_metrics = self.learner.representation_update(self.state, self._replay_batch(), pb)
        self._policy_batch = pb
      jax.block_until_ready(rep_metrics)
    rep_s = time.perf_counter() - tick
    out = {k: float(v) for k, v in {**ppo_metrics, **rep_metrics}.items()}
    out.update({"time/ppo_s": ppo_s, "time/rep_s": rep_s, "time/rep_updates": n_rep},
               **actor_timing_metrics(rollout.timing))
    return out

  def _noise(self) -> jax.Array:
    t = self.config.train
    return learner_lib.noise_scale(self.env_steps, t.total_steps, t.noise_start, t.noise_end)

  def _actor_key(self) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(int(self.config.seed) + 104729), int(self.host["rollouts"]))

  def _stage2(self, stop: _StopFlag, bar) -> None:
    cfg = self.config
    total = cfg.train.total_steps
    pipelined = cfg.train.actor_mode == "pipelined"
    if pipelined and self.env_steps < total:
      self.actor.update_params(self.state.params, self._noise(), self._actor_key())
    while self.env_steps < total and not stop.set:
      tick = time.perf_counter()
      if pipelined:
        rollout = self.actor.get()
      else:
        rollout = self.actor.collect(self.state.params, self._noise(), self._actor_key())
      self.replay.add(*rollout.replay_inputs())  # the actions as executed (clipped)
      m = self._learn(rollout)
      size = int(np.prod(rollout.rewards.shape))
      self.host["env_steps"] += size
      self.host["rollouts"] += 1
      if pipelined and self.env_steps < total:
        self.actor.update_params(self.state.params, self._noise(), self._actor_key())
      episodes = self._log_episodes(rollout)
      m.update({"noise_scale": float(self._noise()), "steps_per_s": size / (time.perf_counter() - tick),
                "wall_s": self.wall_s()})
      self.metrics.write(self.env_steps, m)
      bar.update(size)
      due_eval = self.env_steps // cfg.eval.every > self.host["last_eval_step"] // cfg.eval.every
      eval_return = self.evaluate() if due_eval or self.env_steps >= total else None
      if eval_return is not None or self.env_steps - self._last_ckpt_step >= cfg.log.checkpoint_every:
        self.save(eval_return)
      last = self.host["last_eval"]
      bar.set_postfix_str(f"eval {last:.1f}" if last is not None else
                          (f"train {np.mean([e[0] for e in episodes]):.1f}" if episodes else ""))

  def run(self) -> dict:
    from tqdm import tqdm
    cfg = self.config
    with _StopFlag() as stop, tqdm(total=cfg.train.total_steps, initial=self.env_steps, unit="step",
                                   disable=not self.progress, dynamic_ncols=True, smoothing=0.05) as bar:
      try:
        if self.host["stage"] != STAGE_JOINT:
          self._stage1(stop, bar)
        if self.host["stage"] == STAGE_JOINT and not stop.set:
          self._stage2(stop, bar)
        if stop.set:
          self.save()
      finally:
        self.actor.close()
        self.metrics.close()
        self.checkpointer.close()
    return {"env_steps": self.env_steps, "stage": self.host["stage"], "last_eval": self.host["last_eval"],
            "best_eval": self.host["best_eval"], "wall_s": self.wall_s(), "stopped": stop.set}


def train(config, workdir: str, progress: bool = True) -> dict:
  """Runs or resumes the experiment in `workdir`; returns a summary dict."""
  return Trainer(config, workdir, progress).run()
