"""What the frame-stack baselines share: the stack encoder, the env loop, checkpoints, logs and evaluation.

The CNN is LFA's `networks.Encoder` (the same ConvDown stack, conv_impl and
compute_dtype) with the k-frame stack as input channels. Its Dense head has the
same width as LFA's (2 D: LFA's mu and log-variance), and the baselines use that
whole 2D-vector as the feature, so their actor and critic MLPs see an input as
wide as LFA's x_t = [mu_t, zhat_t].

`StackTrainer` is the loop both algorithms run: vector envs seeded as LFA's
(`trainer.train_env_seed`), a `FrameStacker`, evaluation on LFA's evaluation
seeds every `eval.every` steps, orbax checkpoints every `log.checkpoint_every`
steps and on SIGINT / SIGTERM, `metrics.jsonl`. A subclass implements
`build_state`, `iteration` (a generator that yields the batches it learns from, so one
update can serve the seeds of several runs: `run_lockstep`) and `act_deterministic`.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path
from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import config as config_lib
from lfa_jax import envs as envs_lib
from lfa_jax import evaluation
from lfa_jax import hardware
from lfa_jax import metrics as metrics_lib
from lfa_jax import networks as nets
from lfa_jax import trainer as lfa_trainer
from lfa_jax.baselines import framestack
from lfa_jax.vector import VectorEnv

log = logging.getLogger(__name__)


def stack_obs_shape(config) -> tuple:
  """[H, W, k * C] of this config's stacked observations."""
  info = envs_lib.env_info(config.env_name, **lfa_trainer.env_options(config))
  return framestack.stacked_shape(info.obs_shape, int(config.env.frame_stack))


def encoder_module(config, obs_shape) -> nets.Encoder:
  net = config.net
  channels = tuple(int(c) for c in net.channels)
  stride = 2 ** len(channels)
  if len(obs_shape) != 3 or obs_shape[0] != obs_shape[1] or obs_shape[0] % stride:
    raise ValueError(f"stacked observations must be [H, H, C] with H divisible by {stride}, got {obs_shape}")
  return nets.Encoder(channels, int(net.latent_dim), net.conv_impl,
                      jnp.dtype(hardware.resolve_compute_dtype(net.compute_dtype)))


def features(encoder: nets.Encoder, enc_params, obs: jax.Array) -> jax.Array:
  """u8 [B, H, W, k*C] (or float in [0, 1]) -> the encoder's 2D-wide head output [B, 2D]."""
  x = obs.astype(jnp.float32) / 255.0 if obs.dtype == jnp.uint8 else obs.astype(jnp.float32)
  mu, logvar = encoder.apply({"params": enc_params}, x)
  return jnp.concatenate([mu, logvar], axis=-1)


def over_seeds(update, seed_axis: Optional[str]):
  """`update(state, batch)` itself (None), or over a leading seed axis of both: 'vmap' or 'map' (`lax.map`)."""
  if seed_axis is None:
    return update
  if seed_axis == "vmap":
    return jax.vmap(update)
  if seed_axis == "map":
    return lambda states, batches: jax.lax.map(lambda sb: update(*sb), (states, batches))
  raise ValueError(f"seed_axis must be None, 'vmap' or 'map', got {seed_axis!r}")


def tree_size(tree) -> int:
  return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(tree))) if tree is not None else 0


class StackTrainer:
  """The env loop of a frame-stack baseline in one workdir (see the module docstring)."""

  algo: str = ""

  def __init__(self, config, workdir: str, progress: bool = True):
    config_lib.validate(config)
    if config.algo != self.algo:
      raise ValueError(f"{type(self).__name__} trains algo {self.algo!r}, the config says {config.algo!r}")
    config = hardware.resolve_config(config, workdir)  # before the networks and config.json
    self.config = config
    self.workdir = Path(workdir)
    self.progress = progress
    # Nothing is written to the workdir until the envs and networks are built.
    ckpt_lib.check_config(self.workdir, config)
    t = config.train
    self.k = int(config.env.frame_stack)
    env_fn = lfa_trainer.make_env_fn(config)
    self.eval_env_fn = env_fn
    env_fns = [functools.partial(env_fn, lfa_trainer.train_env_seed(config, i)) for i in range(t.num_envs)]
    self.vec = VectorEnv(env_fns, t.env_workers, restart_seed=int(config.seed))
    try:
      self._start_workdir()
    except BaseException:
      self.vec.close()
      raise

  def _start_workdir(self) -> None:
    """Builds the state, then writes config.json and restores the newest intact checkpoint (if any)."""
    config, t, workdir = self.config, self.config.train, self.workdir
    self.action_space = self.vec.single_action_space
    self.action_spec = nets.ActionSpec.from_space(self.action_space)
    self.obs_shape = framestack.stacked_shape(self.vec.obs_shape, self.k)
    self.stacker = framestack.FrameStacker(t.num_envs, self.vec.obs_shape, self.k)
    self.rng = np.random.default_rng(int(config.seed) + 7919)
    self.state = self.build_state()
    self.host = {"algo": self.algo, "env_steps": 0, "iterations": 0, "episodes": 0, "wall_s": 0.0,
                 "best_eval": None, "last_eval": None, "last_eval_step": 0, "rng": None, "saves": 0}
    ckpt_lib.check_writable(self.workdir, self.workdir / ckpt_lib.CHECKPOINT_DIR)
    ckpt_lib.write_config(self.workdir, config)
    self.checkpointer = ckpt_lib.Checkpointer(self.workdir, keep=config.log.keep)
    try:
      restored = self.checkpointer.restore_intact(self.state)  # falls back past corrupt checkpoints
    except BaseException:
      self.checkpointer.close()
      raise
    resume = None if restored is None else restored[0]
    if restored is not None:
      _, state, host, replay = restored
      ckpt_lib.check_algo(host, self.algo, self.checkpointer.directory / str(resume))
      self.state = state
      self.host.update(host)
      self.rng.bit_generator.state = host["rng"]
      if replay is not None:
        self.load_replay(replay)
      log.info("resumed %s at env step %d", workdir, self.env_steps)
    self.metrics = metrics_lib.MetricsWriter(
        self.workdir, config.log.tensorboard, resume_step=None if resume is None else self.env_steps,
        resume_records=None if resume is None else self.host.get("metrics_records"))
    self._last_ckpt_step = self.env_steps
    self._start = time.perf_counter()
    self._wall0 = float(self.host["wall_s"])
    self.ep_return = np.zeros(t.num_envs)
    self.ep_length = np.zeros(t.num_envs, np.int64)
    self.episodes_done = []
    self.obs = self.vec.reset()
    self.stacks = self.stacker.reset(self.obs)
    self.on_reset(self.obs)

  # -- what a subclass provides -------------------------------------------------

  def build_state(self):
    raise NotImplementedError

  def iteration(self):
    """A generator over one iteration: it collects env steps, yields every batch it learns from,
    is sent back `(state, metrics)` of the update on that batch (it stores the state), and
    returns (steps taken, metrics). Who runs the update decides: `self.update` for this run
    alone (`drive`), or one update vmapped over the seeds of several runs (`run_lockstep`).
    """
    raise NotImplementedError

  def act_deterministic(self, params, stacks):
    raise NotImplementedError

  def on_reset(self, obs: np.ndarray) -> None:
    """Called with the envs' first frames (at start and on resume)."""

  def replay_state(self) -> Optional[Mapping[str, np.ndarray]]:
    return None

  def load_replay(self, state: Mapping[str, np.ndarray]) -> None:
    pass

  # -- stepping -----------------------------------------------------------------

  def env_step(self, actions: np.ndarray):
    """Steps the envs (continuous actions clipped to the bounds); updates stacks and episode stats.

    Returns (StepResult, stacks before the step, final stacks where an episode ended).
    """
    env_actions = actions
    if not self.action_spec.discrete:
      env_actions = np.clip(actions, self.action_spec.low, self.action_spec.high)
    before = self.stacks
    res = self.vec.step(env_actions)
    done = res.terminated | res.truncated
    final = self.stacker.final(res.final_obs)
    self.ep_return += res.reward
    self.ep_length += 1
    finished = []
    for i in np.flatnonzero(done | res.crashed):
      if done[i]:
        finished.append((float(self.ep_return[i]), int(self.ep_length[i])))
      self.ep_return[i], self.ep_length[i] = 0.0, 0
    self.episodes_done.extend(finished)
    self.stacks = self.stacker.step(res.obs, done | res.crashed)
    self.obs = res.obs
    return res, before, final

  # -- bookkeeping --------------------------------------------------------------

  @property
  def env_steps(self) -> int:
    return int(self.host["env_steps"])

  def wall_s(self) -> float:
    return self._wall0 + time.perf_counter() - self._start

  def save(self, eval_return: Optional[float] = None) -> None:
    self.host["wall_s"] = self.wall_s()
    self.host["rng"] = self.rng.bit_generator.state
    self.host["saves"] += 1
    self.host["metrics_records"] = self.metrics.count  # the exact cut-back of metrics.jsonl on resume
    replay = self.replay_state() if self.config.log.save_replay else None
    self.checkpointer.save(self.host["saves"], self.state, self.host, replay, eval_return)
    self._last_ckpt_step = self.env_steps

  def evaluate(self) -> float:
    spec = self.action_spec
    returns = framestack.evaluate_stacked(
        self.act_deterministic, self.state_params(), self.eval_env_fn, lfa_trainer.eval_env_seeds(self.config),
        self.k, None if spec.discrete else np.asarray(spec.low), None if spec.discrete else np.asarray(spec.high))
    self.host["last_eval_step"] = self.env_steps
    return evaluation.record(self.host, self.metrics, self.env_steps, returns, self.wall_s())

  def state_params(self):
    return self.state.params

  @property
  def done(self) -> bool:
    return self.env_steps >= int(self.config.train.total_steps)

  def start_iteration(self):
    """The generator of the next iteration (see `iteration`); `finish_iteration` books its result."""
    self.episodes_done = []
    self.learn_s = 0.0  # seconds in updates this iteration, added by the driver (`learn`, `run_lockstep`)
    self._iteration_tick = time.perf_counter()
    return self.iteration()

  def learn(self, batch):
    """This run's own update on `batch` (the single-run driver), timed into learn_s."""
    tick = time.perf_counter()
    out = jax.block_until_ready(self.update(self.state, batch))
    self.learn_s += time.perf_counter() - tick
    return out

  def finish_iteration(self, steps: int, m: dict) -> None:
    """Counts the steps, logs the iteration and its episodes, evaluates and checkpoints when due."""
    cfg = self.config
    self.host["env_steps"] += steps
    self.host["iterations"] += 1
    if self.episodes_done:
      rets = [e[0] for e in self.episodes_done]
      self.host["episodes"] += len(rets)
      m.update({"train/episode_return": float(np.mean(rets)),
                "train/episode_length": float(np.mean([e[1] for e in self.episodes_done])),
                "train/episodes": len(rets)})
    m.update({"steps_per_s": steps / (time.perf_counter() - self._iteration_tick), "wall_s": self.wall_s()})
    self.metrics.write(self.env_steps, m)
    due = self.env_steps // cfg.eval.every > self.host["last_eval_step"] // cfg.eval.every
    eval_return = self.evaluate() if due or self.done else None
    if eval_return is not None or self.env_steps - self._last_ckpt_step >= cfg.log.checkpoint_every:
      self.save(eval_return)

  def close(self) -> None:
    self.vec.close()
    self.metrics.close()
    self.checkpointer.close()

  def summary(self, stopped: bool) -> dict:
    return {"algo": self.algo, "env_steps": self.env_steps, "last_eval": self.host["last_eval"],
            "best_eval": self.host["best_eval"], "wall_s": self.wall_s(), "stopped": stopped}

  def run(self) -> dict:
    from tqdm import tqdm
    with lfa_trainer._StopFlag() as stop, tqdm(total=int(self.config.train.total_steps), initial=self.env_steps,  # pylint: disable=protected-access
                                               unit="step", disable=not self.progress, dynamic_ncols=True) as bar:
      try:
        while not self.done and not stop.set:
          steps, m = drive(self.start_iteration(), self.learn)
          self.finish_iteration(steps, m)
          bar.update(steps)
          if self.host["last_eval"] is not None:
            bar.set_postfix_str(f"eval {self.host['last_eval']:.1f}")
        if stop.set:
          self.save()
      finally:
        self.close()
    return self.summary(stop.set)


def drive(iteration, update):
  """Runs an iteration generator (`StackTrainer.iteration`) to its end, answering each batch it
  yields with `update(batch) -> (state, metrics)`; returns what the generator returns."""
  try:
    batch = next(iteration)
    while True:
      batch = iteration.send(update(batch))
  except StopIteration as end:
    return end.value


def stack_trees(trees, xp=jnp):
  """Pytrees of one structure -> one pytree with a leading axis (jnp for device state, np for host batches)."""
  return jax.tree_util.tree_map(lambda *xs: xp.stack(xs), *trees)


def index_tree(tree, i: int):
  return jax.tree_util.tree_map(lambda a: a[i], tree)


def run_lockstep(trainers, batched_update, progress: bool = True) -> list[dict]:
  """Trains several runs (one per seed) side by side, their updates batched over a leading seed axis.

  Each round starts one iteration of every unfinished run; whenever the runs still going
  have each yielded a batch, `batched_update(states, batches) -> (states, metrics)` (all
  with a leading axis over those runs, e.g. a jit of `jax.vmap(update)`) runs once for all
  of them. Every run keeps its own envs, replay, host RNG, metrics, evaluations and
  checkpoints, so a run's workdir is that of a run trained alone, and it resumes alone or
  together. Returns each run's summary.
  """
  from tqdm import tqdm
  total = sum(int(t.config.train.total_steps) for t in trainers)
  with lfa_trainer._StopFlag() as stop, tqdm(total=total, initial=sum(t.env_steps for t in trainers), unit="step",  # pylint: disable=protected-access
                                             disable=not progress, dynamic_ncols=True) as bar:
    try:
      while not stop.set:
        active = [t for t in trainers if not t.done]
        if not active:
          break
        gens = [t.start_iteration() for t in active]
        pending, results = {}, {}

        def advance(i, answer):
          try:
            pending[i] = next(gens[i]) if answer is None else gens[i].send(answer)
          except StopIteration as end:
            results[i] = end.value

        for i in range(len(active)):
          advance(i, None)
        while pending:
          idx = sorted(pending)
          states = stack_trees([active[i].state for i in idx])
          batches = stack_trees([pending.pop(i) for i in idx], np)
          tick = time.perf_counter()
          states, metrics = jax.block_until_ready(batched_update(states, batches))
          learn_s = time.perf_counter() - tick
          for j, i in enumerate(idx):
            active[i].learn_s += learn_s  # one call for all: each run logs all of it, as LFA's multiseed does
            advance(i, (index_tree(states, j), index_tree(metrics, j)))
        for i, t in enumerate(active):
          t.finish_iteration(*results[i])
          bar.update(results[i][0])
      if stop.set:
        for t in trainers:
          t.save()
    finally:
      for t in trainers:
        try:
          t.close()
        except Exception:  # close every run's envs even if one fails
          log.exception("closing %s", t.workdir)
  return [t.summary(stop.set) for t in trainers]


def restore_params(workdir, algo: str, build_target, step: Optional[int] = None):
  """(config, params, source) of a baseline workdir's checkpoint, checking its algo first.

  `build_target(config) -> state` builds a fresh state of the right structure.
  """
  config = ckpt_lib.load_config(workdir)
  ckpt_lib.check_algo(config, algo, workdir)
  checkpointer = ckpt_lib.Checkpointer(workdir, create=False)
  try:
    if step is None:
      step = checkpointer.best_step() or checkpointer.latest_step()
    state, host, _ = checkpointer.restore(build_target(config), step, with_replay=False)
    ckpt_lib.check_algo(host, algo, checkpointer.directory / str(step))
  finally:
    checkpointer.close()
  return config, state.params, f"{checkpointer.directory / str(step)} (env step {host['env_steps']})"


def action_space_of(config):
  env = lfa_trainer.make_env_fn(config)(0)
  try:
    return env.action_space
  finally:
    env.close()
