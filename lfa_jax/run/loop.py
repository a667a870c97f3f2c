"""The training loop: one for every algorithm and any number of seeds.

`train(make_agent, config, workdir, seeds)` builds the config's agent (`make_agent`, from `lfa_jax.agents`) over the
seeds and runs its stages in order. An agent is an interface (`Agent`): it builds
the stacked train state, names its stages, takes one step of a stage at a time,
and evaluates its policy. The loop owns everything around that, written once:

* stages and their order, resumed at the stage (and step) a checkpoint left;
* schedules: an evaluation every `eval.every` env steps in the stages that evaluate
  and at the end of training; a checkpoint every `log.checkpoint_every` env steps
  (`log.pretrain_checkpoint_every` updates in a stage counted in updates), after
  every evaluation and at the end of every stage;
* one writer per workdir: the loop holds `layout.WorkdirLock` from its opening to its close,
  so a second process on the same workdir (a second bin/train.py, a retried cluster task) is
  refused at once, naming the holder; a lock left by a dead process of this host is taken over;
* SIGINT / SIGTERM: a checkpoint, then a return with `stopped_by` the signal's name, a line
  "stopped at step N by SIGTERM; the same command resumes", and `stopped` in summary.json;
  bin/train.py then exits 128 + the signal's number (130 SIGINT, 143 SIGTERM: `exit_status`).
  The same after a named stage (`stop_after`, exit 0), so a run that spans several sessions
  can stop where its resume loses nothing (say, the end of LFA's Stage 1);
* divergence: after `train.max_nonfinite_steps` consecutive non-finite (skipped) updates of a
  seed the run stops with `TrainingDiverged`, keeping the checkpoints it has;
* exact resume where it is cheap: a resume in Stage 1 (before Stage 2's first rollout) runs
  the random collection again (`Agent.regenerate_replay`), so the envs stand where they stood
  and the run goes on as the uninterrupted one, checked against the saved replay's sha256; a
  resume later restarts the training envs' episodes (their state is not saved), so it is not
  the uninterrupted run: a line says so, and `starts[-1]["exact"]` records which;
* logs: each seed's metrics.jsonl (episode returns included, and the machine's load
  average as `time/load_avg`), cut back to the restored checkpoint on resume (a torn last
  line cut and a gap named, in a warning and in summary.json's `log_gaps`);
  summary.json, with every (re)start's env step, stage, machine and time (`starts`);
* checkpoints: the stacked state, the host counters of the loop and the agent,
  every seed's numpy Generator and replay (`lfa_jax.run.checkpoint`, atomic, verified);
* the workdir layout of `lfa_jax.run.layout`.

Nothing is written to the workdir until the agent (its envs and networks) is built:
a start that fails there leaves the workdir as it was.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional, Protocol, Sequence

import jax
import numpy as np

from lfa_jax.errors import UsageError
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax import config as config_lib
from lfa_jax.run import evaluation
from lfa_jax import hardware
from lfa_jax.run import metrics as metrics_lib
from lfa_jax.run import layout
from lfa_jax.run import seeds as seeds_lib

log = logging.getLogger(__name__)

DONE = layout.DONE  # the stage name of a finished run


class StepOut(NamedTuple):
  """What one step of a stage did, for every seed.

  steps: env steps taken by each seed (all seeds step together); metrics: one dict per
  seed, written at the env step after the step (empty: nothing to write); episodes: per
  seed, the (return, length) of the episodes that finished.
  """
  steps: int
  metrics: Sequence[dict]
  episodes: Sequence[Sequence[tuple]] = ()


class Stage(NamedTuple):
  """One stage of an agent's training.

  step(state, env_steps) -> (state, StepOut); done(env_steps) -> bool, checked before
  every step. One checkpoint every `save_every` units of the stage's work (0: only at
  the stage's end), counted by progress() (None: env steps). evaluates: an evaluation
  every eval.every env steps and at the end of training. finish(state, env_steps) ->
  per-seed metrics written when the stage ends (None: nothing). replay_required: the
  stage cannot resume from a checkpoint without its replay (one packed for a commit by
  `lfa_jax.run.layout.pack`) unless the agent rebuilds it exactly (`regenerate_replay`,
  checked against the saved digest; the env steps go to the host's `replay_rebuilt`); a
  stage that refills the replay before it samples it resumes from one with an empty replay
  and a warning, and the loop records the env step in `replay_dropped`.
  """
  name: str
  step: Callable[[Any, int], tuple]
  done: Callable[[int], bool]
  save_every: int
  progress: Optional[Callable[[], int]] = None
  evaluates: bool = False
  finish: Optional[Callable[[Any, int], Sequence[dict]]] = None
  replay_required: bool = False


class Agent(Protocol):
  """What the loop needs from an algorithm trained over `seeds` in lockstep."""

  algo: str
  configs: Sequence[Any]  # one config per seed

  def init_state(self) -> Any:
    """The train state of every seed, stacked on a leading seed axis."""

  def stages(self) -> Sequence[Stage]:
    """The stages, in order."""

  def evaluate(self, state, seed_set: str = "select") -> Sequence[np.ndarray]:
    """Returns of the policy of every seed on that seed's `seed_set` episodes."""

  def on_evaluate(self, state, env_steps: int) -> Sequence[dict]:
    """Extra per-seed metrics written with each evaluation (may be empty dicts)."""

  def state_dict(self) -> dict:
    """The agent's host counters and numpy Generator states (JSON)."""

  def load_state_dict(self, state: dict) -> None: ...

  def replay_state(self) -> Optional[Sequence[dict]]:
    """Each seed's replay as arrays (None: the agent keeps none)."""

  def load_replay_state(self, replays: Sequence[dict]) -> None:
    """Replaces each seed's replay ({}: empties it)."""

  def regenerate_replay(self, env_steps: int) -> Optional[Sequence[dict]]:
    """Each seed's replay as it stood at `env_steps`, rebuilt (and loaded) by running again what wrote it, where
    that is deterministic, as a fresh agent's random Stage 1 collection is; None where the agent cannot. The
    loop keeps it only if it matches the digest saved with the checkpoint."""

  def close(self) -> None: ...


class StopFlag:
  """Set by SIGINT / SIGTERM; the loop saves a checkpoint and returns."""

  def __init__(self):
    self.set = False
    self.signum: Optional[int] = None  # the first signal that came
    self._old = {}

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      try:
        self._old[sig] = signal.signal(sig, self._handle)
      except ValueError:  # not the main thread
        pass
    return self

  def _handle(self, signum, frame):
    log.warning("%s: saving a checkpoint and stopping", signal.Signals(signum).name)
    if self.signum is None:
      self.signum = int(signum)
    self.set = True

  def __exit__(self, *exc):
    for sig, old in self._old.items():
      signal.signal(sig, old)


def _load_avg() -> Optional[float]:
  try:
    return round(os.getloadavg()[0], 2)
  except (AttributeError, OSError):  # not on every platform
    return None


class TrainingDiverged(ckpt_lib.CheckpointError):
  """Updates kept coming out non-finite (train.max_nonfinite_steps in a row): the run cannot learn as configured."""


def exit_status(summary: dict) -> int:
  """The exit status of a training command: 128 + the signal's number for a run stopped by a signal (130 SIGINT,
  143 SIGTERM, as shells report them), else 0 (finished, or stopped where `stop_after` asked)."""
  name = summary.get("stopped_by")
  if name in ("SIGINT", "SIGTERM"):
    return 128 + int(signal.Signals[name])
  return 0


def _update_counts(state) -> Optional[tuple]:
  """(non-finite updates so far, applied updates so far), per seed, from a train state's counters; None where the
  state has none."""
  bad = getattr(state, "nonfinite_steps", None)
  if bad is None:
    return None
  applied = [getattr(state, k) for k in ("rep_steps", "ppo_steps", "updates") if getattr(state, k, None) is not None]
  bad, applied = jax.device_get((bad, applied))
  return np.asarray(bad, np.int64).reshape(-1), sum(np.asarray(a, np.int64).reshape(-1) for a in applied)


def due(before: int, after: int, every: int) -> bool:
  """Whether a multiple of `every` lies in (before, after]."""
  return every > 0 and after // every > before // every


class Loop:
  """Runs one agent's stages in one workdir; see the module docstring."""

  def __init__(self, make_agent: Callable[[Any, Sequence[int], str], Agent], config, workdir: str,
               seeds: Optional[Sequence[int]] = None, progress: bool = True, seed_exec: Optional[str] = None,
               stop_after: Optional[str] = None):
    config_lib.validate(config)
    self.seeds = seeds_lib.check_seeds([int(config.seed)] if seeds is None else seeds)
    config = hardware.resolve_config(config, workdir)  # before the networks and config.json
    self.config = seeds_lib.seed_config(config, self.seeds[0])
    self.workdir = Path(workdir)
    self.progress = progress
    self.seed_exec = seeds_lib.resolve_seed_exec(seed_exec or config.train.seed_exec)
    self.agent, self.checkpointer, self.logs = None, None, []
    # One writer per workdir, before anything reads or writes it; released by _close.
    self._lock = layout.WorkdirLock(self.workdir)
    self._lock.acquire()
    try:
      self._open(make_agent, stop_after)
    except BaseException:
      self._close()
      raise

  def _open(self, make_agent, stop_after) -> None:
    self._check_seeds_file()
    ckpt_lib.check_config(self.workdir, self.config)
    if not (self.workdir / ckpt_lib.CHECKPOINT_DIR).exists() and any(self.workdir.glob(f"seed_*/{layout.PARAMS_RECORD}")):
      raise ckpt_lib.CheckpointError(
          f"{self.workdir} is a params-only copy of a finished run (bin/pack.py --params_only): it evaluates, but "
          f"training cannot resume from it. Train in a new workdir.")
    self.agent = make_agent(self.config, self.seeds, self.seed_exec)
    self.exact_resume = None  # set by _restore: whether the resumed run goes on as the uninterrupted one
    self.state = self.agent.init_state()
    self._stages = list(self.agent.stages())
    names = [st.name for st in self._stages]
    if stop_after is not None and stop_after not in names:
      raise UsageError(f"stop_after {stop_after!r} is not a stage of {self.agent.algo}; its stages are {names}")
    self.stop_after = stop_after
    dirs = [layout.seed_dir(self.workdir, s) for s in self.seeds]
    ckpt_lib.check_writable(self.workdir, self.workdir / ckpt_lib.CHECKPOINT_DIR, *dirs)
    ckpt_lib.write_config(self.workdir, self.config)
    ckpt_lib.write_json_atomic(self.workdir / layout.SEEDS_FILE, {"seeds": self.seeds})
    for c, d in zip(self.agent.configs, dirs):
      ckpt_lib.write_config(d, c)
    self.checkpointer = ckpt_lib.Checkpointer(self.workdir, keep=self.config.log.keep)
    self.host = {"algo": self.agent.algo, "seeds": self.seeds, "seed_exec": self.seed_exec,
                 "stage": self._stages[0].name, "env_steps": 0, "wall_s": 0.0, "last_eval_step": 0, "saves": 0,
                 "per_seed": [{"episodes": 0, "best_eval": None, "last_eval": None} for _ in self.seeds]}
    restored = self.checkpointer.restore_intact(self.state)  # falls back past corrupt checkpoints
    self.resumed_from = None if restored is None else restored[0]
    if restored is not None:
      self._restore(*restored)
    resume_step = None if restored is None else self.env_steps
    # Where and when each (re)start ran: a run that spans sessions may move between machines.
    start = {"env_steps": self.env_steps, "stage": self.host["stage"], "machine": self.config.log.machine,
             "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if restored is not None:
      start["exact"] = bool(self.exact_resume)
    self.host["starts"] = list(self.host.get("starts", [])) + [start]
    for i, d in enumerate(dirs):
      records = None if restored is None else self.host["per_seed"][i].get("metrics_records")
      self.logs.append(metrics_lib.MetricsWriter(d, self.config.log.tensorboard, resume_step=resume_step,
                                                 resume_records=records))
      if self.logs[-1].gap is not None:
        self.host["log_gaps"] = list(self.host.get("log_gaps", [])) + [
            dict(self.logs[-1].gap, seed=self.seeds[i], start=len(self.host["starts"]) - 1)]
    self._updates = _update_counts(self.state)
    self._stopped_by = None
    self._progress_at_save = self._stage_progress()
    self._saved_at = None if restored is None else self._position()
    self._start = time.perf_counter()
    self._wall0 = float(self.host["wall_s"])

  # -- workdir ------------------------------------------------------------------------

  def _check_seeds_file(self) -> None:
    path = self.workdir / layout.SEEDS_FILE
    if path.exists() and ckpt_lib.has_checkpoint(self.workdir):  # no checkpoint: a fresh workdir
      old = layout.read_seeds(self.workdir)
      if old != self.seeds:
        raise ckpt_lib.CheckpointError(
            f"workdir {self.workdir} holds seeds {old}, not {self.seeds}. Pass the same seeds to resume, "
            f"or use a new workdir.")

  def _restore(self, step: int, state, host: dict, replay) -> None:
    where = self.checkpointer.directory / str(step)
    ckpt_lib.check_algo(host, self.agent.algo, where)
    if host.get("seeds") != self.seeds:
      raise ckpt_lib.CheckpointError(f"checkpoint {where} holds seeds {host.get('seeds')}, not {self.seeds}")
    if "agent" not in host:
      raise ckpt_lib.CheckpointError(
          f"checkpoint {where} was written by an older version of the training loop: it still evaluates "
          f"(bin/evaluate.py --seed_index), but training cannot resume it. Start a new workdir.")
    self.state = state
    self.agent.load_state_dict(host.pop("agent"))
    host["seed_exec"] = self.seed_exec  # may change on resume: same numerics
    self.host.update(host)
    last = self._stages[-1]
    if self.host["stage"] == DONE and not last.done(self.env_steps):  # resumed with a larger budget
      self.host["stage"] = last.name
    if replay is not None and self._collect_again(step, replay):
      pass  # the envs stand where the run's stood: it goes on exactly
    elif replay is not None:
      self.agent.load_replay_state([replay[f"seed_{s}"] for s in self.seeds])
    elif self.agent.replay_state() is not None:  # the agent keeps a replay; this checkpoint has none
      self._resume_without_replay(step, where)
    log.info("resumed %s from checkpoint %d at env step %d (stage %s)", self.workdir, step, self.env_steps,
             self.host["stage"])
    if not self.exact_resume and self._stage() is not None:
      log.warning("this resume at env step %d (stage %s) is not exactly the uninterrupted run: the training envs "
                  "start new episodes from reset (their state inside an episode is not saved), so the records from "
                  "here on differ from an uninterrupted run's (docs/faults.md)", self.env_steps, self.host["stage"])

  def _collect_again(self, step: int, replay) -> bool:
    """Stage 1, before Stage 2's first rollout: runs the checkpoint's random collection again on the fresh
    envs, so they end where the run's did (mid-episode) and the resumed run is the uninterrupted one. Kept
    only if the frames match the saved replay's sha256; otherwise the saved replay is loaded (False)."""
    self.exact_resume = self._stage() is None  # a finished run: nothing left to differ
    if self._stage() is None or self.env_steps == 0:
      self.exact_resume = True
      return False
    rebuilt = self.agent.regenerate_replay(self.env_steps)
    if rebuilt is None:
      return False
    got = ckpt_lib.tree_digest({f"seed_{s}": r for s, r in zip(self.seeds, rebuilt)})
    want = self.checkpointer.saved_digests(step).get(ckpt_lib.REPLAY_ITEM) or ckpt_lib.tree_digest(dict(replay))
    if got != want:
      log.warning("checkpoint %d: collecting its %d random steps again gave other frames than its replay (sha256 "
                  "%s, saved %s): resuming on the saved replay", step, self.env_steps, got[:12], want[:12])
      return False
    log.info("checkpoint %d: collected its %d random steps again (sha256 matches the saved replay's), so the "
             "envs stand where they stood: the resume is exact", step, self.env_steps)
    self.exact_resume = True
    return True

  def _resume_without_replay(self, step: int, where: Path) -> None:
    """A checkpoint without the replay (a packed workdir): rebuild it where the agent can, else refill or refuse."""
    stage = self._stage()
    if stage is None:  # a finished run: nothing will sample the replay
      return
    rebuilt = self.agent.regenerate_replay(self.env_steps)
    if rebuilt is not None:
      want = self.checkpointer.saved_digests(step).get(ckpt_lib.REPLAY_ITEM)
      got = ckpt_lib.tree_digest({f"seed_{s}": r for s, r in zip(self.seeds, rebuilt)})
      if got == want:
        log.info("checkpoint %d has no replay: rebuilt it by collecting its %d steps again (sha256 matches the "
                 "saved replay's)", step, self.env_steps)
        self.host["replay_rebuilt"] = list(self.host.get("replay_rebuilt", [])) + [self.env_steps]
        self.exact_resume = True  # collected again: the envs stand where the run's stood
        return
      self.agent.load_replay_state([{} for _ in self.seeds])
      log.warning("checkpoint %d has no replay, and collecting its steps again gave other data than the saved "
                  "replay (sha256 %s, saved %s)", step, got[:12], str(want)[:12])
    if stage.replay_required:
      raise ckpt_lib.CheckpointError(
          f"checkpoint {where} has no replay (a packed workdir, or one saved with log.save_replay=False), and "
          f"stage {stage.name!r} cannot continue without the data it holds"
          + (", which collecting it again did not reproduce" if rebuilt is not None else "")
          + ". Resume from the workdir that wrote it, or start a new workdir.")
    log.warning("checkpoint %d has no replay: stage %s resumes at env step %d with an empty replay that its "
                "next rollouts refill (the data stored before it is lost)", step, stage.name, self.env_steps)
    self.host["replay_dropped"] = list(self.host.get("replay_dropped", [])) + [self.env_steps]

  @property
  def env_steps(self) -> int:
    """Environment steps of each seed (all seeds advance together)."""
    return int(self.host["env_steps"])

  def wall_s(self) -> float:
    return self._wall0 + time.perf_counter() - self._start

  def _stage(self) -> Optional[Stage]:
    return next((s for s in self._stages if s.name == self.host["stage"]), None)

  def _stage_progress(self) -> int:
    return self._progress(self._stage())

  def _progress(self, stage: Optional[Stage]) -> int:
    if stage is None:
      return 0
    return stage.progress() if stage.progress is not None else self.env_steps

  def _position(self) -> tuple:
    """Where the run stands: its stage, env step and the stage's progress (what a checkpoint would hold)."""
    return self.host["stage"], self.env_steps, self._stage_progress()

  def save(self, eval_returns: Optional[Sequence[float]] = None) -> None:
    self.host["wall_s"] = self.wall_s()
    for h, writer in zip(self.host["per_seed"], self.logs):
      h["metrics_records"] = writer.count  # the exact cut-back of its metrics.jsonl on resume
    self.host["saves"] += 1
    host = dict(self.host, agent=self.agent.state_dict())
    replays = self.agent.replay_state() if self.config.log.save_replay else None
    replay = None if replays is None else {f"seed_{s}": r for s, r in zip(self.seeds, replays)}
    mean = None if eval_returns is None else float(np.mean(eval_returns))
    # Checkpoints are numbered by save, not by env step: the end of Stage 1's collection
    # and the end of its pre-training share an env step. host["env_steps"] has the step.
    self.checkpointer.save(self.host["saves"], self.state, host, replay, mean)
    self._progress_at_save = self._stage_progress()
    self._saved_at = self._position()
    self.write_summary()

  def _variant(self) -> str:
    """LFA's variant, or the baseline's algo (the name of a row in the reports)."""
    return self.config.variant if self.agent.algo == "lfa" else self.agent.algo

  def write_summary(self) -> dict:
    summary = {"algo": self.agent.algo, "variant": self._variant(),
               "env_name": self.config.env_name, "seeds": self.seeds, "seed_exec": self.seed_exec,
               "backend": jax.default_backend(), "env_steps": self.env_steps,
               "total_steps": int(self.config.train.total_steps), "stage": self.host["stage"],
               "wall_s": self.wall_s(), "starts": self.host.get("starts", []),
               "stopped": self._stopped_by is not None, "stopped_by": self._stopped_by,
               "log_gaps": self.host.get("log_gaps", []),
               "last_eval": {str(s): h["last_eval"] for s, h in zip(self.seeds, self.host["per_seed"])},
               "best_eval": {str(s): h["best_eval"] for s, h in zip(self.seeds, self.host["per_seed"])}}
    ckpt_lib.write_json_atomic(self.workdir / layout.SUMMARY_FILE, summary)
    return summary

  # -- booking ------------------------------------------------------------------------

  def _write(self, per_seed: Sequence[dict]) -> None:
    for writer, m in zip(self.logs, per_seed):
      if m:
        writer.write(self.env_steps, m)

  def _check_finite(self) -> None:
    """Counts each seed's consecutive non-finite (skipped) updates; raises TrainingDiverged past the limit."""
    if self._updates is None:
      return
    now = _update_counts(self.state)
    bad, good = now[0] - self._updates[0], now[1] - self._updates[1]
    self._updates = now
    limit = int(self.config.train.max_nonfinite_steps)
    for i, h in enumerate(self.host["per_seed"]):
      run = int(h.get("nonfinite_run", 0))
      run = run + int(bad[i]) if good[i] == 0 else int(bad[i])  # an applied update ends a run of skipped ones
      h["nonfinite_run"] = run
      if limit and run >= limit:
        lr = self.config.optim.lr
        raise TrainingDiverged(
            f"seed {self.seeds[i]}: {run} updates in a row were non-finite and skipped, by env step "
            f"{self.env_steps} (stage {self.host['stage']}): the step size is likely too large (optim.lr {lr}) or "
            f"the inputs badly scaled (the env's observations or rewards). Lower optim.lr and train in a new "
            f"workdir; the checkpoints saved before this point are kept. train.max_nonfinite_steps "
            f"({limit}) sets this limit, 0 turns it off")

  def _book(self, out: StepOut) -> None:
    """Counts a step's env steps, adds the episodes it finished to each seed's record, writes them."""
    self._check_finite()
    self.host["env_steps"] += int(out.steps)
    load = _load_avg()
    records = []
    for m in out.metrics:
      r = dict(m)
      if m and out.steps:
        r["wall_s"] = self.wall_s()
      if m and load is not None:
        r["time/load_avg"] = load  # the machine's 1-minute load average: how shared the cores were
      records.append(r)
    for i, episodes in enumerate(out.episodes):
      if episodes:
        self.host["per_seed"][i]["episodes"] += len(episodes)
        records[i].update({"train/episode_return": float(np.mean([e[0] for e in episodes])),
                           "train/episode_length": float(np.mean([e[1] for e in episodes])),
                           "train/episodes": len(episodes)})
    self._write(records)

  def evaluate(self) -> list[float]:
    """Evaluates every seed on its selection seeds; books eval/* and the agent's extra metrics."""
    means = []
    for h, writer, returns in zip(self.host["per_seed"], self.logs, self.agent.evaluate(self.state)):
      means.append(evaluation.record(h, writer, self.env_steps, returns, self.wall_s()))
    self._write(self.agent.on_evaluate(self.state, self.env_steps))
    self.host["last_eval_step"] = self.env_steps
    return means

  # -- running ------------------------------------------------------------------------

  def _run_stage(self, stage: Stage, stop: StopFlag, bar) -> bool:
    """Steps `stage` until it is done or a stop; returns whether it finished."""
    total = int(self.config.train.total_steps)
    while not stop.set:
      if stage.done(self.env_steps):
        break
      before = self.env_steps
      self.state, out = stage.step(self.state, before)
      self._book(out)
      bar.update(int(out.steps))
      finished = stage.done(self.env_steps)
      evals = None
      if stage.evaluates and (due(self.host["last_eval_step"], self.env_steps, int(self.config.eval.every))
                              or self.env_steps >= total):
        evals = self.evaluate()
        bar.set_postfix_str(f"eval {np.mean(evals):.1f}")
      if finished:
        return self._finish(stage, evals)
      if evals is not None or (not stop.set and stage.save_every
                               and self._progress(stage) - self._progress_at_save >= stage.save_every):
        self.save(evals)
    if stop.set:
      return False
    return self._finish(stage, None)

  def _finish(self, stage: Stage, evals) -> bool:
    if stage.finish is not None:
      self._write(stage.finish(self.state, self.env_steps))
    names = [s.name for s in self._stages]
    i = names.index(stage.name)
    self.host["stage"] = names[i + 1] if i + 1 < len(names) else DONE
    self.save(evals)
    return True

  def run(self) -> dict:
    from tqdm import tqdm
    cfg = self.config
    desc = f"{self._variant()} x{len(self.seeds)}" if len(self.seeds) > 1 else None
    stopped_after = None
    with StopFlag() as stop, tqdm(total=int(cfg.train.total_steps), initial=self.env_steps, unit="step",
                                  disable=not self.progress, dynamic_ncols=True, smoothing=0.05, desc=desc) as bar:
      try:
        for stage in self._stages:
          if self.host["stage"] != stage.name:
            continue
          self._progress_at_save = self._progress(stage)
          if not self._run_stage(stage, stop, bar):
            break
          bar.set_postfix_str(f"{stage.name} done")
          if stage.name == self.stop_after and self.host["stage"] != DONE:  # _finish saved a checkpoint
            stopped_after = stage.name
            self._stopped_by = "stop_after"
            log.info("stage %s finished at env step %d: stopping as asked (stop_after); the same command "
                     "without it resumes at stage %s", stage.name, self.env_steps, self.host["stage"])
            break
        if stop.set:
          signum = getattr(stop, "signum", None)
          self._stopped_by = signal.Signals(signum).name if signum is not None else "stop"
        if stop.set and self._saved_at != self._position():  # a stop right after a save writes no copy of it
          self.save()
        summary = self.write_summary()
        if stop.set:
          log.warning("stopped at step %d by %s; the same command resumes", self.env_steps, self._stopped_by)
      except OSError as e:
        if not ckpt_lib.no_space(e):
          raise
        raise ckpt_lib.disk_full_error(self.workdir, "the logs or summary", None, self.checkpointer.latest_step()
                                       ) from None
      finally:
        self._close()
    return dict(summary, stopped=stop.set or stopped_after is not None, stopped_after=stopped_after)

  def _close(self) -> None:
    try:
      if getattr(self, "agent", None) is not None:
        self.agent.close()
    finally:
      try:
        for writer in self.logs:
          writer.close()
        if self.checkpointer is not None:
          self.checkpointer.close()
      finally:
        self._lock.release()


def train(make_agent, config, workdir: str, seeds: Optional[Sequence[int]] = None, progress: bool = True,
          seed_exec: Optional[str] = None, start_from: Optional[str] = None,
          start_step: Optional[int] = None, stop_after: Optional[str] = None) -> dict:
  """Runs (or resumes) `config` over `seeds` (default: config.seed alone) in `workdir`; returns its summary.

  `make_agent(config, seeds, seed_exec)` builds the agent (the entry points pass
  `lfa_jax.agents.make_agent`; this module imports no algorithm).

  `start_from`: a new workdir begins at checkpoint `start_step` (default: the latest) of that
  run, under `config` (`lfa_jax.run.layout.fork`; the same call again resumes it). A
  compute_dtype of 'auto' takes the source run's. `stop_after`: a stage name (LFA: 'collect',
  'pretrain', 'joint'); the run saves and returns when that stage ends, with `stopped` and
  `stopped_after` set in the summary (a run already past it just continues). A signal stop
  returns with `stopped_by` its name; `exit_status(summary)` is the command's exit status.
  """
  if start_from is not None:
    config_lib.validate(config)
    config = hardware.resolve_config(config, start_from)  # 'auto' keeps the dtype the source computed in
    record = layout.fork(start_from, workdir, config, start_step)
    log.info("%s starts from checkpoint %d of %s (env step %d, stage %s); changed fields: %s", workdir,
             record["step"], record["workdir"], record["env_steps"], record["stage"],
             ", ".join(f"{k} {v['from']!r} -> {v['to']!r}" for k, v in record["changes"].items()) or "none")
  elif start_step is not None:
    raise UsageError("start_step needs start_from: the run whose checkpoint to start from")
  return Loop(make_agent, config, workdir, seeds, progress, seed_exec, stop_after).run()
