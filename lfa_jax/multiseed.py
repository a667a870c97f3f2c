"""Several seeds of one variant in one process: the seed is a leading axis of the train state.

`MultiLearner(config, n_seeds, seed_exec)` runs the learner's own update steps
(`learner._rep_step` for pre-training and representation updates,
`learner._ppo_step` for PPO) over a stacked `TrainState` whose every array has a
leading seed axis [S, ...], inside one jit:

* 'vmap': `jax.vmap` over the seed axis (the usual win on a GPU);
* 'map':  `lax.map` over it (a loop inside the jit; one compile, no batched convs);
* 'loop': one jit of the single-seed step, called per seed (what S separate runs
  compile), with one jitted unstack before and one stack after;
* 'auto': 'loop' on the CPU backend, 'vmap' elsewhere. On XLA CPU a vmapped conv
  net lowers to batched / grouped convolutions, measured 3.3x slower than
  sequential calls; `bin/bench_seeds.py` measures all three. On Take Cover, 5 seeds,
  2 CPU cores: 386 s per 10k steps of every seed with vmap, 288 with map, 298 with
  loop (map and loop are within this machine's noise; README).

All three compute the same function of each seed's state and batch; seed s of a
stacked state evolves as a single run of seed s does (tests/test_multiseed.py).
Each step takes an `active` mask bool[S]: an inactive seed keeps its state
unchanged (pre-training epochs can have fewer batches for one seed than another).

`MultiSeedTrainer(config, seeds, workdir)` is the training procedure of
`lfa_jax.trainer` for all seeds in lockstep. Every seed has its own envs (seeded
by `trainer.train_env_seed` of its own config), its own `Actor` (so the acting
function is applied per seed over that seed's envs; all share one jitted act
function), its own replay buffer and numpy Generator, and its own
`seed_<s>/metrics.jsonl` with the single-seed trainer's metric names. The
learner's `time/ppo_s` and `time/rep_s` are those of the one call for all seeds.

Workdir layout:

    config.json          the variant's config (its `seed` field is the first seed)
    seeds.json           {"seeds": [...]}: checked on resume
    checkpoints/<n>/     orbax: the stacked state, host counters of every seed, every replay
    seed_<s>/config.json the config of seed s alone (for plots and tools that read one run)
    seed_<s>/metrics.jsonl
    summary.json         seeds, seed_exec, env steps, wall-clock, last / best eval per seed

`load_seed_agent(workdir, i)` restores seed i alone for evaluation.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax import actor as actor_lib
from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import config as config_lib
from lfa_jax import evaluation
from lfa_jax import health as health_lib
from lfa_jax import hardware
from lfa_jax import learner as learner_lib
from lfa_jax import losses
from lfa_jax import metrics as metrics_lib
from lfa_jax import networks as nets
from lfa_jax import trainer
from lfa_jax.replay import ReplayBuffer

log = logging.getLogger(__name__)

SEED_EXECS = ("vmap", "map", "loop")
SEEDS_FILE = "seeds.json"
SUMMARY_FILE = "summary.json"
# Variants the multi-seed loop drives: all of them, through the single-seed trainer's own
# replay-batch methods (pairs, or BPTT sequences for rnn_pred) and the actor's LSTM carry.
SUPPORTED_VARIANTS = config_lib.VARIANTS


# ----------------------------------------------------------------------------- checks


def resolve_seed_exec(seed_exec: str, backend: Optional[str] = None) -> str:
  """'auto' -> 'loop' on CPU, 'vmap' on an accelerator; other names are checked and returned."""
  if seed_exec == "auto":
    backend = backend or jax.default_backend()
    return "loop" if backend == "cpu" else "vmap"
  if seed_exec not in SEED_EXECS:
    raise ValueError(f"seed_exec must be one of {SEED_EXECS} or 'auto', got {seed_exec!r}")
  return seed_exec


def check_seeds(seeds: Sequence[Any]) -> list[int]:
  """The seeds as ints; raises on none, on a non-integer and on a duplicate."""
  if not len(seeds):
    raise ValueError("need at least one seed")
  out = []
  for s in seeds:
    try:
      out.append(int(str(s).strip()))
    except ValueError:
      raise ValueError(f"seed {s!r} is not an integer") from None
  dupes = sorted({s for s in out if out.count(s) > 1})
  if dupes:
    raise ValueError(f"duplicate seed(s) {dupes} in {out}: each seed must appear once")
  return out


def check_variant(variant: str) -> None:
  """Raises ValueError for an unknown variant and NotImplementedError for one not driven here yet."""
  if variant not in config_lib.VARIANTS:
    raise ValueError(f"unknown variant {variant!r}; expected one of {config_lib.VARIANTS}")
  if variant not in SUPPORTED_VARIANTS:
    raise NotImplementedError(f"variant {variant!r} is not supported by the multi-seed trainer; "
                              f"supported: {', '.join(SUPPORTED_VARIANTS)}")


def seed_config(config, seed: int):
  """A copy of `config` with `seed` set (the config of one seed's single run)."""
  c = config.copy_and_resolve_references() if hasattr(config, "copy_and_resolve_references") else config.copy()
  with c.unlocked() if hasattr(c, "unlocked") else _nullcontext():
    c.seed = int(seed)
  return c


class _nullcontext:
  def __enter__(self):
    return self

  def __exit__(self, *exc):
    return False


# ----------------------------------------------------------------------------- stacking


def stack(trees: Sequence[Any]):
  """[tree_0, ..., tree_{S-1}] -> one tree with a leading seed axis (static fields from tree_0)."""
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def index(tree, i: int):
  """Seed i of a stacked tree."""
  return jax.tree_util.tree_map(lambda a: a[i], tree)


def np_stack(trees: Sequence[Any]):
  """Host-side stack of per-seed numpy batches."""
  return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)


@functools.lru_cache(maxsize=None)
def _unstacker(n: int):
  return jax.jit(lambda tree: [index(tree, i) for i in range(n)])


_stacker = jax.jit(lambda trees: stack(trees))


def unstack(tree, n: int) -> list:
  """A stacked tree as n per-seed trees, in one dispatch."""
  return _unstacker(n)(tree)


@functools.lru_cache(maxsize=None)
def act_fn(deterministic: bool):
  """One jitted acting function per process, shared by every seed's actor (compiled once)."""
  return learner_lib.make_act_fn(deterministic=deterministic)


def build_states(config, seeds: Sequence[int], action_space) -> learner_lib.TrainState:
  """The stacked train state: seed s is exactly `trainer.build` of the config with seed s."""
  return stack([trainer.build(seed_config(config, s), action_space) for s in seeds])


# ----------------------------------------------------------------------------- the learner


def _masked(step):
  """step(state, *args) -> (state, *outs), with the new state kept only where `active`."""
  def run(state, active, *args):
    new, *outs = step(state, *args)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
    return (new, *outs)
  return run


class MultiLearner:
  """The learner's update steps over a train state stacked on a leading seed axis [S, ...].

  `pretrain_step(states, batch, active=None)`, `representation_update(states, batch,
  policy_batch, active=None)` and `ppo_update(states, rollout, active=None)` take
  batches stacked the same way ([S, B, ...], rollouts [S, T, N, ...]) and return what
  the single-seed `Learner` steps return, with a leading seed axis on every array.
  The states are donated.
  """

  def __init__(self, config: Mapping[str, Any], n_seeds: int, seed_exec: str = "auto"):
    self.config = config
    self.n_seeds = int(n_seeds)
    self.seed_exec = resolve_seed_exec(seed_exec)
    cfg = learner_lib._freeze(config)
    steps = {
        "pretrain_step": lambda s, b: learner_lib._rep_step(s, b, None, cfg),
        "representation_update": lambda s, b, p: learner_lib._rep_step(s, b, p, cfg),
        "ppo_update": lambda s, r: learner_lib._ppo_step(s, r, cfg),
    }
    for name, step in steps.items():
      setattr(self, "_" + name, self._over_seeds(step))

  def _over_seeds(self, step):
    if self.seed_exec == "vmap":
      return jax.jit(jax.vmap(_masked(step)), donate_argnums=0)
    if self.seed_exec == "map":
      masked = _masked(step)
      return jax.jit(lambda states, active, *args: jax.lax.map(lambda xs: masked(*xs), (states, active, *args)),
                     donate_argnums=0)
    single = jax.jit(step, donate_argnums=0)  # the single-seed Learner's jit
    n = self.n_seeds

    def loop(states, active, *args):
      per_seed = unstack(states, n)
      del states  # the unstacked copies replace it
      arg_seeds = [unstack(a, n) if a is not None else [None] * n for a in args]
      outs = [None] * n
      active = np.asarray(active)
      for i in range(n):
        if active[i]:
          per_seed[i], *outs[i] = single(per_seed[i], *(a[i] for a in arg_seeds))
      ref = next(o for o in outs if o is not None)
      outs = [o if o is not None else jax.tree_util.tree_map(jnp.zeros_like, ref) for o in outs]
      return (_stacker(per_seed), *_stacker([tuple(o) for o in outs]))
    return loop

  def _active(self, active):
    if active is None:
      return np.ones(self.n_seeds, bool)
    active = np.asarray(active, bool)
    if active.shape != (self.n_seeds,):
      raise ValueError(f"active must be bool[{self.n_seeds}], got shape {active.shape}")
    return active

  def pretrain_step(self, states, batch, active=None):
    return self._pretrain_step(states, self._active(active), batch)

  def representation_update(self, states, batch, policy_batch, active=None):
    return self._representation_update(states, self._active(active), batch, policy_batch)

  def ppo_update(self, states, rollout, active=None):
    return self._ppo_update(states, self._active(active), rollout)


# ----------------------------------------------------------------------------- one seed's host side


class _SeedRun:
  """What one seed owns on the host: config, envs + actor, replay, numpy Generator, log, counters.

  Mirrors the host side of `trainer.Trainer` for one seed, so that seed's rollouts,
  replay batches and metrics are those of its single run.
  """

  # The single-seed trainer's own batch makers (they read config, spec, replay and rng):
  # replay pairs, or sequences of train.bptt transitions for rnn_pred.
  replay_batch = trainer.Trainer._replay_batch
  epoch_batches = trainer.Trainer._epoch_batches

  def __init__(self, config, workdir: Path, act):
    self.config = config
    self.spec: Optional[nets.NetSpec] = None  # set by the trainer once the params exist
    self.seed = int(config.seed)
    self.workdir = workdir
    t = config.train
    env_fn = trainer.make_env_fn(config)
    env_fns = [functools.partial(env_fn, trainer.train_env_seed(config, i)) for i in range(t.num_envs)]
    self.actor = actor_lib.Actor(
        env_fns, act, t.rollout_len, num_workers=t.env_workers, seed=self.seed,
        mode=t.actor_mode, latent_dim=config.net.latent_dim, carry_dim=nets.carry_dim(config))
    self.eval_env_fn = env_fn
    self.health = health_lib.Monitor(config, env_fn)
    self.policy_batch = None  # the last representation update's policy-term samples, for rep/grad_norm/*
    self.replay = ReplayBuffer(t.replay_capacity)
    self.rng = np.random.default_rng(self.seed + 7919)
    self.host = {"episodes": 0, "best_eval": None, "last_eval": None, "rng": None,
                 "pretrain_epoch_rng": None, "pretrain_sums": {}, "pretrain_n": 0}
    self.metrics = None  # `open_log`, once the trainer has restored its checkpoint

  def open_log(self, resume_step: Optional[int]) -> None:
    """Writes seed_<s>/config.json and opens its metrics.jsonl, cut back to the restored checkpoint."""
    ckpt_lib.write_config(self.workdir, self.config)
    self.metrics = metrics_lib.MetricsWriter(
        self.workdir, self.config.log.tensorboard, resume_step=resume_step,
        resume_records=None if resume_step is None else self.host.get("metrics_records"))

  def actor_key(self, rollouts: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(self.seed + 104729), int(rollouts))

  def log_episodes(self, step: int, rollout) -> list:
    episodes = rollout.episodes()
    self.host["episodes"] += len(episodes)
    if episodes:
      rets = np.array([e[0] for e in episodes])
      lens = np.array([e[1] for e in episodes])
      self.metrics.write(step, {"train/episode_return": float(rets.mean()),
                                "train/episode_length": float(lens.mean()), "train/episodes": len(episodes)})
    return episodes

  def ppo_rollout(self, spec: nets.NetSpec, rollout) -> learner_lib.Rollout:
    """The learner's view of this seed's rollout (as `Trainer._learn` builds it)."""
    cfg = self.config
    gae_in = actor_lib.rollout_targets(rollout._replace(rewards=rollout.rewards * float(cfg.loss.reward_scale)),
                                       cfg.loss.gamma)
    return learner_lib.Rollout(
        x=trainer._policy_x(spec, rollout.mu, rollout.zhat), actions=rollout.actions, logp=rollout.logp,
        values=rollout.values, rewards=gae_in.rewards, discounts=gae_in.discounts, last_value=rollout.last_value,
        noise_std=rollout.noise_std, mask=gae_in.mask)

  def rep_inputs(self, flat: dict, size: int):
    """One representation update's (replay batch, policy batch), drawn as `Trainer._learn` draws them."""
    t = self.config.train
    idx = trainer.sample_policy_rows(self.rng, flat["pool"], t.policy_batch)
    pb = losses.PolicyObsBatch(*(flat[k][idx] for k in ("obs", "zhat", "actions", "logp", "adv", "ret", "noise")))
    self.policy_batch = pb
    return self.replay_batch(), pb

  def log_health(self, step: int, params: nets.Params) -> None:
    """Books this seed's representation-health figures (`rep/*`), as `Trainer.log_health` does."""
    self.health.record(self.metrics, step, params, self.health_batch, self.policy_batch)

  def health_batch(self, rng: np.random.Generator):
    return self.replay_batch(rng) if self.replay.num_valid_pairs else None

  def close(self) -> None:
    try:
      self.actor.close()
    finally:
      if self.metrics is not None:
        self.metrics.close()


# ----------------------------------------------------------------------------- the trainer


class MultiSeedTrainer:
  """Trains every seed of one config in lockstep, in one process; see the module docstring."""

  def __init__(self, config, seeds: Sequence[int], workdir: str, progress: bool = True,
               seed_exec: Optional[str] = None):
    config_lib.validate(config)
    if config.get("algo", "lfa") != "lfa":
      raise ValueError(f"the multi-seed trainer trains LFA variants; config.algo is {config.algo!r}")
    check_variant(config.variant)
    self.seeds = check_seeds(seeds)
    config = hardware.resolve_config(config, workdir)  # before the networks and config.json
    self.configs = [seed_config(config, s) for s in self.seeds]
    trainer._check_schedule(self.configs[0])
    self.config = self.configs[0]
    self.workdir = Path(workdir)
    self.progress = progress
    self.seed_exec = resolve_seed_exec(seed_exec or config.train.seed_exec)
    # Nothing is written to the workdir until every seed's envs and the networks are built.
    self._check_seeds_file()
    ckpt_lib.check_config(self.workdir, self.config)
    self.host = {"env_steps": 0, "stage": trainer.STAGE_COLLECT, "pretrain_epoch": 0, "rollouts": 0,
                 "wall_s": 0.0, "last_eval_step": 0, "saves": 0, "seeds": self.seeds, "seed_exec": self.seed_exec,
                 "pretrain_updates": 0, "pretrain_batch": 0, "pretrain_epoch_s": 0.0}
    self.learner = MultiLearner(self.config, len(self.seeds), self.seed_exec)
    self.act = act_fn(False)
    self.act_deterministic = act_fn(True)
    self.runs: list[_SeedRun] = []
    self.checkpointer = None
    resume = None
    try:
      for c in self.configs:
        self.runs.append(_SeedRun(c, self.workdir / f"seed_{c.seed}", self.act))
      self.states = build_states(self.config, self.seeds, self.runs[0].actor.vec.single_action_space)
      self.spec = self.states.params.spec
      for run in self.runs:
        run.spec = self.spec
      ckpt_lib.check_writable(self.workdir, self.workdir / ckpt_lib.CHECKPOINT_DIR, *(r.workdir for r in self.runs))
      ckpt_lib.write_config(self.workdir, self.config)
      _write_json(self.workdir / SEEDS_FILE, {"seeds": self.seeds})
      self.checkpointer = ckpt_lib.Checkpointer(self.workdir, keep=config.log.keep)
      restored = self.checkpointer.restore_intact(self.states)  # falls back past corrupt checkpoints
      if restored is not None:
        resume = restored[0]
        self._restore(*restored)
        log.info("resumed %s from checkpoint %d at env step %d (stage %s)", workdir, resume, self.env_steps,
                 self.host["stage"])
      for run in self.runs:
        run.open_log(None if resume is None else self.env_steps)
    except BaseException:
      self._close_runs()
      if self.checkpointer is not None:
        self.checkpointer.close()
      raise
    self.resumed_from = resume
    self._last_ckpt_step = self.env_steps
    self._start = time.perf_counter()
    self._wall0 = float(self.host["wall_s"])

  # -- workdir ------------------------------------------------------------------------

  def _check_seeds_file(self) -> None:
    path = self.workdir / SEEDS_FILE
    if path.exists() and ckpt_lib.has_checkpoint(self.workdir):  # no checkpoint: a fresh workdir
      old = json.loads(path.read_text())["seeds"]
      if old != self.seeds:
        raise ckpt_lib.CheckpointError(
            f"workdir {self.workdir} holds seeds {old}, not {self.seeds}. Pass the same --seeds to resume, "
            f"or use a new workdir.")

  def _restore(self, step: int, states, host: dict, replay) -> None:
    """Takes over a restored checkpoint (`Checkpointer.restore_intact`)."""
    self.states = states
    if host.get("seeds") != self.seeds:
      raise ckpt_lib.CheckpointError(f"checkpoint {step} holds seeds {host.get('seeds')}, not {self.seeds}")
    per_seed = host.pop("per_seed")
    host["seed_exec"] = self.seed_exec  # may change on resume: same numerics
    self.host.update(host)
    for run, h in zip(self.runs, per_seed):
      run.host.update(h)
      run.rng.bit_generator.state = h["rng"]
      if replay is not None and f"seed_{run.seed}" in replay:
        run.replay.load_state_dict(replay[f"seed_{run.seed}"])

  @property
  def env_steps(self) -> int:
    """Environment steps of each seed (all seeds advance together)."""
    return int(self.host["env_steps"])

  def wall_s(self) -> float:
    return self._wall0 + time.perf_counter() - self._start

  def save(self, eval_returns: Optional[Sequence[float]] = None) -> None:
    self.host["wall_s"] = self.wall_s()
    for run in self.runs:
      run.host["rng"] = run.rng.bit_generator.state
      run.host["metrics_records"] = run.metrics.count  # the exact cut-back of its metrics.jsonl on resume
    host = dict(self.host, per_seed=[dict(r.host) for r in self.runs])
    replay = ({f"seed_{r.seed}": r.replay.state_dict() for r in self.runs} if self.config.log.save_replay else None)
    host["saves"] = self.host["saves"] = self.host["saves"] + 1
    mean = None if eval_returns is None else float(np.mean(eval_returns))
    self.checkpointer.save(self.host["saves"], self.states, host, replay, mean)
    self._last_ckpt_step = self.env_steps
    self.write_summary()

  def write_summary(self) -> dict:
    summary = {"variant": self.config.variant, "env_name": self.config.env_name, "seeds": self.seeds,
               "seed_exec": self.seed_exec, "backend": jax.default_backend(), "env_steps": self.env_steps,
               "total_steps": int(self.config.train.total_steps), "stage": self.host["stage"],
               "wall_s": self.wall_s(),
               "last_eval": {str(r.seed): r.host["last_eval"] for r in self.runs},
               "best_eval": {str(r.seed): r.host["best_eval"] for r in self.runs}}
    _write_json(self.workdir / SUMMARY_FILE, summary)
    return summary

  def per_seed_params(self) -> list:
    return unstack(self.states.params, len(self.seeds))

  def evaluate(self) -> list[float]:
    means = []
    for run, params in zip(self.runs, self.per_seed_params()):
      returns = evaluation.evaluate(params, run.eval_env_fn, trainer.eval_env_seeds(run.config),
                                    self.act_deterministic)
      means.append(evaluation.record(run.host, run.metrics, self.env_steps, returns, self.wall_s()))
      run.log_health(self.env_steps, params)
    self.host["last_eval_step"] = self.env_steps
    return means

  # -- stage 1 ------------------------------------------------------------------------

  def _stage1(self, stop, bar) -> None:
    t = self.config.train
    chunk = t.num_envs * t.rollout_len
    while self.host["stage"] == trainer.STAGE_COLLECT:
      if self.env_steps >= t.pretrain_steps or stop.set:
        break
      n = min(chunk, t.pretrain_steps - self.env_steps)
      steps = None
      for run in self.runs:
        data = run.actor.collect_random(n)
        run.replay.add(data.obs, data.actions, data.is_first)
        steps = int(np.prod(data.rewards.shape))
        run.log_episodes(self.env_steps + steps, data)
      self.host["env_steps"] += steps
      bar.update(steps)
      if self.env_steps < t.pretrain_steps and self.env_steps - self._last_ckpt_step >= self.config.log.checkpoint_every:
        self.save()
    if stop.set:
      return
    if self.host["stage"] == trainer.STAGE_COLLECT:
      self.host["stage"] = trainer.STAGE_PRETRAIN
      self.save()
    every = int(self.config.log.get("pretrain_checkpoint_every", 0))
    host = self.host
    while host["pretrain_epoch"] < t.pretrain_epochs and not stop.set:
      # Resumable mid-epoch as trainer.PretrainEpoch: each seed's Generator is rewound to the state
      # that drew its epoch order, and the lockstep batches already done are skipped.
      done = int(host["pretrain_batch"])
      for run in self.runs:
        if not done:
          run.host.update(pretrain_epoch_rng=run.rng.bit_generator.state, pretrain_sums={}, pretrain_n=0)
        else:
          run.rng.bit_generator.state = run.host["pretrain_epoch_rng"]
      if not done:
        host["pretrain_epoch_s"] = 0.0
      tick = time.perf_counter()
      epochs = [r.epoch_batches() for r in self.runs]
      last = [None] * len(self.runs)
      index = 0
      while not stop.set:
        active = np.zeros(len(self.runs), bool)
        for i, it in enumerate(epochs):
          batch = next(it, None)
          if batch is not None:
            last[i], active[i] = batch, True
        if not active.any():
          break
        if any(b is None for b in last):
          raise RuntimeError("a seed's replay has no full pre-training batch; raise train.pretrain_steps")
        index += 1
        if index <= done:
          continue
        self.states, m = self.learner.pretrain_step(self.states, np_stack(last), active)
        m = jax.device_get(m)
        for i in np.flatnonzero(active):
          h = self.runs[i].host
          for k, v in m.items():
            h["pretrain_sums"][k] = h["pretrain_sums"].get(k, 0.0) + float(v[i])
          h["pretrain_n"] += 1
        host["pretrain_batch"] += 1
        host["pretrain_updates"] += 1
        if stop.set:
          break  # the stop checkpoint resumes this epoch at its next batch
        if every and host["pretrain_updates"] % every == 0:
          now = time.perf_counter()
          host["pretrain_epoch_s"] += now - tick
          tick = now
          self.save()
      host["pretrain_epoch_s"] += time.perf_counter() - tick
      if stop.set:
        break
      host["pretrain_epoch"] += 1
      for run in self.runs:
        h = run.host
        summary = {k: v / max(h["pretrain_n"], 1) for k, v in h["pretrain_sums"].items()}
        summary.update({"pretrain/epoch": host["pretrain_epoch"], "pretrain/epoch_s": host["pretrain_epoch_s"],
                        "pretrain/updates": host["pretrain_updates"]})
        run.metrics.write(self.env_steps, {f"pretrain/{k}" if "/" not in k else k: v for k, v in summary.items()})
        h.update(pretrain_epoch_rng=None, pretrain_sums={}, pretrain_n=0)
      host.update(pretrain_batch=0, pretrain_epoch_s=0.0)
      bar.set_postfix_str(f"pretrain epoch {self.host['pretrain_epoch']}/{t.pretrain_epochs}")
    if not stop.set:
      self.host["stage"] = trainer.STAGE_JOINT
      for run, params in zip(self.runs, self.per_seed_params()):
        run.log_health(self.env_steps, params)  # the representation as Stage 1 leaves it
      self.save()

  # -- stage 2 ------------------------------------------------------------------------

  def _learn(self, rollouts: list) -> list[dict]:
    cfg = self.config
    ro = np_stack([run.ppo_rollout(self.spec, r) for run, r in zip(self.runs, rollouts)])
    tick = time.perf_counter()
    self.states, ppo_metrics, (adv, ret) = self.learner.ppo_update(self.states, ro)
    jax.block_until_ready(ppo_metrics)
    ppo_s = time.perf_counter() - tick
    before = self.env_steps
    size = int(np.prod(rollouts[0].rewards.shape))
    n_rep = 0 if cfg.variant == "fixedrep" else (before + size) // cfg.train.rep_every - before // cfg.train.rep_every
    rep_metrics = {}
    tick = time.perf_counter()
    if n_rep:
      adv, ret = np.asarray(adv), np.asarray(ret)
      flat = lambda a: np.asarray(a).reshape(size, *np.shape(a)[2:])
      flats = [{"obs": flat(r.obs), "zhat": flat(r.zhat), "actions": flat(r.actions), "logp": flat(r.logp),
                "adv": flat(adv[i]), "ret": flat(ret[i]), "noise": flat(r.noise_std),
                "pool": trainer.policy_sample_pool(r.crashed)} for i, r in enumerate(rollouts)]
      for _ in range(n_rep):
        batches, pbs = zip(*(run.rep_inputs(f, size) for run, f in zip(self.runs, flats)))
        self.states, rep_metrics = self.learner.representation_update(self.states, np_stack(batches), np_stack(pbs))
      jax.block_until_ready(rep_metrics)
    rep_s = time.perf_counter() - tick
    ppo_metrics, rep_metrics = jax.device_get(ppo_metrics), jax.device_get(rep_metrics)
    out = []
    for i, r in enumerate(rollouts):
      m = {k: float(v[i]) for k, v in {**ppo_metrics, **rep_metrics}.items()}
      m.update({"time/ppo_s": ppo_s, "time/rep_s": rep_s, "time/rep_updates": n_rep},
               **trainer.actor_timing_metrics(r.timing))
      out.append(m)
    return out

  def _noise(self) -> jax.Array:
    t = self.config.train
    return learner_lib.noise_scale(self.env_steps, t.total_steps, t.noise_start, t.noise_end)

  def _hand_params(self) -> None:
    for run, params in zip(self.runs, self.per_seed_params()):
      run.actor.update_params(params, self._noise(), run.actor_key(self.host["rollouts"]))

  def _stage2(self, stop, bar) -> None:
    cfg = self.config
    total = cfg.train.total_steps
    pipelined = cfg.train.actor_mode == "pipelined"
    if pipelined and self.env_steps < total:
      self._hand_params()
    while self.env_steps < total and not stop.set:
      tick = time.perf_counter()
      if pipelined:
        rollouts = [run.actor.get() for run in self.runs]
      else:
        noise, rollouts = self._noise(), []
        for run, params in zip(self.runs, self.per_seed_params()):
          rollouts.append(run.actor.collect(params, noise, run.actor_key(self.host["rollouts"])))
      for run, r in zip(self.runs, rollouts):
        run.replay.add(*r.replay_inputs())  # the actions as executed (clipped)
      ms = self._learn(rollouts)
      size = int(np.prod(rollouts[0].rewards.shape))
      self.host["env_steps"] += size
      self.host["rollouts"] += 1
      if pipelined and self.env_steps < total:
        self._hand_params()
      sps = size * len(self.runs) / (time.perf_counter() - tick)
      for run, r, m in zip(self.runs, rollouts, ms):
        run.log_episodes(self.env_steps, r)
        m.update({"noise_scale": float(self._noise()), "steps_per_s": sps / len(self.runs),
                  "steps_per_s_all_seeds": sps, "wall_s": self.wall_s()})
        run.metrics.write(self.env_steps, m)
      bar.update(size)
      due_eval = self.env_steps // cfg.eval.every > self.host["last_eval_step"] // cfg.eval.every
      evals = self.evaluate() if due_eval or self.env_steps >= total else None
      if evals is not None or self.env_steps - self._last_ckpt_step >= cfg.log.checkpoint_every:
        self.save(evals)
      if evals is not None:
        bar.set_postfix_str(f"eval mean {np.mean(evals):.1f}")

  # -- run ----------------------------------------------------------------------------

  def _close_runs(self) -> None:
    for run in self.runs:
      try:
        run.close()
      except Exception:  # close every seed's envs even if one fails
        log.exception("closing seed %d", run.seed)

  def run(self) -> dict:
    from tqdm import tqdm
    cfg = self.config
    with trainer._StopFlag() as stop, tqdm(total=cfg.train.total_steps, initial=self.env_steps, unit="step",
                                           disable=not self.progress, dynamic_ncols=True, smoothing=0.05,
                                           desc=f"{cfg.variant} x{len(self.seeds)}") as bar:
      try:
        if self.host["stage"] != trainer.STAGE_JOINT:
          self._stage1(stop, bar)
        if self.host["stage"] == trainer.STAGE_JOINT and not stop.set:
          self._stage2(stop, bar)
        if stop.set:
          self.save()
        summary = self.write_summary()
      finally:
        self._close_runs()
        self.checkpointer.close()
    return dict(summary, stopped=stop.set)


def train(config, seeds: Sequence[int], workdir: str, progress: bool = True, seed_exec: Optional[str] = None) -> dict:
  """Runs or resumes every seed of `config` in `workdir`; returns the summary dict."""
  return MultiSeedTrainer(config, seeds, workdir, progress, seed_exec).run()


# ----------------------------------------------------------------------------- evaluation of one seed


def is_multiseed_workdir(path: str | os.PathLike) -> bool:
  return (Path(path) / SEEDS_FILE).exists()


def read_seeds(path: str | os.PathLike) -> list[int]:
  return [int(s) for s in json.loads((Path(path) / SEEDS_FILE).read_text())["seeds"]]


def load_seed_agent(workdir: str | os.PathLike, seed_index: int, step: Optional[int] = None):
  """Seed `seed_index` (a position in seeds.json) of a multi-seed workdir, as an `export.Agent`."""
  from lfa_jax import export
  workdir = Path(workdir)
  if not is_multiseed_workdir(workdir):
    raise ckpt_lib.CheckpointError(f"{workdir} is not a multi-seed workdir (no {SEEDS_FILE}); drop --seed_index")
  seeds = read_seeds(workdir)
  if not 0 <= seed_index < len(seeds):
    raise ckpt_lib.CheckpointError(f"--seed_index {seed_index} is out of range: {workdir} holds seeds {seeds} "
                                   f"(indices 0..{len(seeds) - 1})")
  config = seed_config(ckpt_lib.load_config(workdir), seeds[seed_index])
  single = export._target_params(config)
  target = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(seeds), *a.shape)), single)
  checkpointer = ckpt_lib.Checkpointer(workdir, create=False)
  try:
    if step is None:
      step = checkpointer.best_step() or checkpointer.latest_step()
    states, host, _ = checkpointer.restore(target, step, with_replay=False)
  finally:
    checkpointer.close()
  return export.Agent(config, index(states.params, seed_index),
                      f"{checkpointer.directory / str(step)} seed {seeds[seed_index]} (env step {host['env_steps']})")


def _write_json(path: Path, obj) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_suffix(path.suffix + ".tmp")
  tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
  os.replace(tmp, path)
