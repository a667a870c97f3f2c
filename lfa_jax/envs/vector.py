"""A small multiprocessing vector env: same-step autoreset and restartable workers.

gymnasium's AsyncVectorEnv runs one process per environment and cannot restart
a dead one. Here W worker processes each own a contiguous block of the N
environments (W = 0 steps them all in the calling process), observations travel
through shared memory, and a worker that dies or hangs is replaced, its
environments reset, and the loss reported per environment as `crashed`.

Autoreset is same-step: when an environment ends (terminated or truncated) its
worker resets it at once; the step returns the reset observation as `obs` and
the true last observation of the episode as `final_obs`, so the caller can
bootstrap a truncated episode. An action is never applied to an ended episode.

Asynchronous stepping addresses a range of environments, [lo, hi), so a caller
can act on one half of the environments while the workers step the other half:
`step_async(actions, lo, hi)` sends, `step_wait()` returns the oldest range sent.

This module imports no JAX, so worker processes start quickly.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import multiprocessing as mp
import multiprocessing.connection
import pickle
import time
import traceback
from multiprocessing import shared_memory as mp_shm
from typing import Any, Callable, List, NamedTuple, Optional, Sequence

import gymnasium as gym
import numpy as np

log = logging.getLogger(__name__)

EnvFn = Callable[[], gym.Env]


class StepResult(NamedTuple):
  """The outcome of one step of n environments.

  Attributes:
    obs: u8[n, *obs_shape], the observation to act on next: the reset
      observation where an episode ended or a worker was restarted.
    reward: f32[n].
    terminated: bool[n], the episode reached a terminal state on this step.
    truncated: bool[n], the episode was cut (time limit) on this step.
    final_obs: u8[n, *obs_shape], the true last observation of the episode
      where terminated | truncated; equal to `obs` elsewhere.
    crashed: bool[n], the environment's worker died before this step was
      taken: the action was not applied, reward is 0, terminated and truncated
      are False, and `obs` is the first observation of a fresh episode.
    sim_s: seconds the workers spent inside env.step / env.reset for this
      step, summed over workers (busy time, not wall time).
  """
  obs: np.ndarray
  reward: np.ndarray
  terminated: np.ndarray
  truncated: np.ndarray
  final_obs: np.ndarray
  crashed: np.ndarray
  sim_s: float = 0.0


class WorkerError(RuntimeError):
  """An environment failed where a restart cannot help (construction, first reset)."""


# -- environment block: shared by worker processes and the in-process mode ------


class _EnvBlock:
  """Steps a list of environments with same-step autoreset."""

  def __init__(self, env_fns: Sequence[EnvFn]):
    self.envs = [fn() for fn in env_fns]
    self.last_obs: List[Optional[np.ndarray]] = [None] * len(self.envs)

  def reset(self, seeds: Sequence[Optional[int]]) -> List[np.ndarray]:
    for i, (env, seed) in enumerate(zip(self.envs, seeds)):
      obs, _ = env.reset(seed=None if seed is None else int(seed))
      self.last_obs[i] = obs
    return self.last_obs

  def step(self, i: int, action: Any):
    """Returns (obs, reward, terminated, truncated, final_obs or None)."""
    obs, reward, terminated, truncated, _ = self.envs[i].step(action)
    final = None
    if terminated or truncated:
      final = obs
      obs, _ = self.envs[i].reset()
    self.last_obs[i] = obs
    return obs, float(reward), bool(terminated), bool(truncated), final

  def close(self) -> None:
    for env in self.envs:
      env.close()


def _as_env_action(space: gym.Space, action: np.ndarray):
  if isinstance(space, gym.spaces.Discrete):
    return int(action)
  return np.asarray(action, dtype=space.dtype)


def _attach(name: str, num_envs: int, obs_shape) -> tuple:
  shm = mp_shm.SharedMemory(name=name)
  frames = np.ndarray((2, num_envs, *obs_shape), np.uint8, buffer=shm.buf)
  return shm, frames


def _worker_main(conn, env_fns, first: int, num_envs: int) -> None:
  """Worker process loop. Global env i is local i - first.

  Commands (tuples): ('attach', name, obs_shape); ('reset', seeds);
  ('step', lo, hi, actions, skip); ('close',). Replies: ('ok', ...) or
  ('error', traceback) after which the worker exits.
  """
  shm = frames = None
  try:
    block = _EnvBlock(env_fns)
    space = block.envs[0].action_space
    conn.send(("ok", block.envs[0].observation_space, space))
    while True:
      cmd = conn.recv()
      if cmd[0] == "attach":
        shm, frames = _attach(cmd[1], num_envs, cmd[2])
      elif cmd[0] == "reset":
        obs = block.reset(cmd[1])
        if frames is not None:
          frames[0, first:first + len(obs)] = np.stack(obs)
          conn.send(("ok", None))
        else:
          conn.send(("ok", np.stack(obs)))
      elif cmd[0] == "step":
        _, lo, hi, actions, skip = cmd
        n = hi - lo
        rew, term, trunc = np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool)
        finals = {}
        tick = time.perf_counter()
        for j in range(n):
          i = lo + j - first
          if skip[j]:
            continue
          obs, rew[j], term[j], trunc[j], final = block.step(i, _as_env_action(space, actions[j]))
          if frames is not None:
            frames[0, lo + j] = obs
            if final is not None:
              frames[1, lo + j] = final
          elif final is not None:
            finals[j] = final
        sim_s = time.perf_counter() - tick
        if frames is not None:
          conn.send(("ok", rew, term, trunc, None, None, sim_s))
        else:
          obs = np.stack([block.last_obs[lo + j - first] for j in range(n)])
          conn.send(("ok", rew, term, trunc, obs, finals, sim_s))
      elif cmd[0] == "close":
        block.close()
        conn.send(("ok",))
        return
      else:
        raise ValueError(f"unknown command {cmd[0]!r}")
  except (KeyboardInterrupt, EOFError, BrokenPipeError):
    pass
  except Exception:  # reported to the parent, which decides
    try:
      conn.send(("error", traceback.format_exc()))
    except (BrokenPipeError, OSError):
      pass
  finally:
    if shm is not None:
      del frames
      shm.close()


# -- a scripted environment for tests and benchmarks ------------------------------


class CountingEnv(gym.Env):
  """A scripted env whose frames encode where it is, for tests and benchmarks.

  Frame u8[*obs_shape], flattened: [0] env_id, [1] episode (mod 256, the first
  reset is episode 0), [2] t within the episode, [3] the last action executed
  (discrete: the index; continuous: round(100 * (a[0] + 1)) of the clipped
  a[0]), [4] the seed of the last seeded reset (mod 256); the rest is 0.
  Reward `reward` every step; the episode ends after `episode_length` steps,
  terminated if `terminate` else truncated. Stepping an ended episode raises.
  `step_cost_s` busy-waits per step to stand in for a simulator.
  """

  metadata = {"render_modes": []}

  def __init__(self, env_id: int = 0, episode_length: int = 5, terminate: bool = False,
               obs_shape: Sequence[int] = (8, 8, 1), num_actions: int = 3,
               continuous: bool = False, reward: float = 1.0, step_cost_s: float = 0.0):
    if int(np.prod(obs_shape)) < 5:
      raise ValueError(f"obs_shape {obs_shape} needs at least 5 pixels")
    self.env_id, self.episode_length, self.terminate = env_id, episode_length, terminate
    self.reward, self.step_cost_s = float(reward), float(step_cost_s)
    self.observation_space = gym.spaces.Box(0, 255, tuple(obs_shape), np.uint8)
    if continuous:
      self.action_space = gym.spaces.Box(-1.0, 1.0, (num_actions,), np.float32)
    else:
      self.action_space = gym.spaces.Discrete(num_actions)
    self._episode, self._t, self._done = -1, 0, True
    self._last_action, self._seed = 0, 0

  def _frame(self) -> np.ndarray:
    frame = np.zeros(self.observation_space.shape, np.uint8)
    flat = frame.reshape(-1)
    flat[:5] = (self.env_id % 256, self._episode % 256, self._t % 256, self._last_action, self._seed % 256)
    return frame

  def reset(self, *, seed: Optional[int] = None, options=None):
    super().reset(seed=seed)
    if seed is not None:
      self._seed = seed
    self._episode, self._t, self._done, self._last_action = self._episode + 1, 0, False, 0
    return self._frame(), {}

  def step(self, action):
    if self._done:
      raise RuntimeError("CountingEnv.step after the episode ended, without reset")
    if self.step_cost_s:
      end = time.perf_counter() + self.step_cost_s
      while time.perf_counter() < end:
        pass
    if isinstance(self.action_space, gym.spaces.Discrete):
      self._last_action = int(action)
    else:
      a = float(np.clip(np.asarray(action).reshape(-1)[0], -1.0, 1.0))
      self._last_action = int(round(100 * (a + 1)))
    self._t += 1
    ended = self._t >= self.episode_length
    self._done = ended
    return self._frame(), self.reward, ended and self.terminate, ended and not self.terminate, {}


# -- the vector env --------------------------------------------------------------


class _Worker:
  """Parent-side handle of one worker process."""

  def __init__(self, index: int, first: int, count: int):
    self.index, self.first, self.count = index, first, count
    self.process = None
    self.conn = None
    self.restarts = 0


class _Pending(NamedTuple):
  lo: int
  hi: int
  workers: List[int]
  skip: np.ndarray  # bool[hi - lo], envs not stepped (reported crashed)
  lost: set  # workers whose reply died with them
  actions: Optional[np.ndarray] = None  # in-process mode: the actions
  future: Optional[concurrent.futures.Future] = None  # in-process mode on a thread: the step


class VectorEnv:
  """N environments stepped by W worker processes with same-step autoreset.

  Args:
    env_fns: zero-argument environment constructors, picklable when
      num_workers > 0 (e.g. functools.partial(make_env, name, seed=s)).
    num_workers: worker processes; each steps a contiguous block of about N/W
      environments. 0 steps every environment in this process.
    thread: with num_workers=0, step the envs on one background thread, so a
      step overlaps the caller's work wherever the simulator releases the GIL
      (ViZDoom runs its engine in a process of its own and does); False steps
      them inside step_wait(). In-process envs are not restarted on faults:
      their exceptions propagate.
    seeds: seeds of the first reset per environment; None leaves the first
      reset to the environment (make_env seeds it).
    restart_seed: base of the seeds a restarted environment is reset with,
      seed(i, r) = SeedSequence([restart_seed, i, r]); restarts never replay
      the episodes of the first start.
    start_method: multiprocessing start method; 'spawn' and 'forkserver' are
      safe beside JAX's threads, 'fork' is not.
    shared_memory: observations through shared memory (else through the pipes).
    step_timeout: seconds without a reply after which a worker is presumed hung,
      killed and restarted.
    max_restarts: restarts allowed over the env's life before faults are fatal.
  """

  def __init__(self, env_fns: Sequence[EnvFn], num_workers: int = 1, *, thread: bool = True,
               seeds: Optional[Sequence[Optional[int]]] = None, restart_seed: int = 0,
               start_method: str = "spawn", shared_memory: bool = True,
               step_timeout: float = 60.0, max_restarts: int = 100):
    env_fns = list(env_fns)
    self.num_envs = len(env_fns)
    if self.num_envs == 0:
      raise ValueError("env_fns is empty")
    if not 0 <= num_workers <= self.num_envs:
      raise ValueError(f"num_workers must be in [0, {self.num_envs}] for {self.num_envs} envs, got {num_workers}")
    if seeds is not None and len(seeds) != self.num_envs:
      raise ValueError(f"seeds must have one entry per env ({self.num_envs}), got {len(seeds)}")
    self.num_workers = num_workers
    self._env_fns = env_fns
    self._first_seeds = list(seeds) if seeds is not None else [None] * self.num_envs
    self._restart_seed = int(restart_seed)
    self._use_shm = bool(shared_memory) and num_workers > 0
    self._step_timeout = float(step_timeout)
    self._max_restarts = int(max_restarts)
    self.num_restarts = 0
    self._pending: collections.deque = collections.deque()
    self._fresh = np.zeros(self.num_envs, bool)  # restarted, not yet reported as crashed
    self._reset_done = False
    self._closed = False
    self._broken = None  # why the env can no longer step, once it cannot
    self._shm = None
    self._block = None
    self._executor = None
    self._workers: List[_Worker] = []
    if num_workers == 0:
      self._block = _EnvBlock(env_fns)
      if thread:
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lfa-env")
      self.single_observation_space = self._block.envs[0].observation_space
      self.single_action_space = self._block.envs[0].action_space
    else:
      try:
        pickle.dumps(env_fns)
      except Exception as e:
        raise TypeError("env_fns must be picklable to reach worker processes; use "
                        "functools.partial of a module-level function") from e
      self._ctx = mp.get_context(start_method)
      blocks = np.array_split(np.arange(self.num_envs), num_workers)
      self._workers = [_Worker(w, int(b[0]), len(b)) for w, b in enumerate(blocks)]
      self._owner = np.concatenate([np.full(len(b), w) for w, b in enumerate(blocks)])
      try:
        for w in self._workers:  # all start at once; then each is awaited
          self._spawn(w)
        spaces = [self._await_ready(w) for w in self._workers]
      except BaseException:
        self.close()
        raise
      for w, sp in zip(self._workers, spaces):
        if sp != spaces[0]:
          self.close()
          raise ValueError(f"worker {w.index}'s envs have spaces {sp}, worker 0's {spaces[0]}")
      self.single_observation_space, self.single_action_space = spaces[0]
    space = self.single_observation_space
    if not (isinstance(space, gym.spaces.Box) and space.dtype == np.uint8):
      self.close()
      raise TypeError(f"observations must be a uint8 Box, got {space}")
    self.obs_shape = tuple(space.shape)
    if self._use_shm:
      size = 2 * self.num_envs * int(np.prod(self.obs_shape))
      self._shm = mp_shm.SharedMemory(create=True, size=size)
      self._frames = np.ndarray((2, self.num_envs, *self.obs_shape), np.uint8, buffer=self._shm.buf)
      for w in self._workers:
        w.conn.send(("attach", self._shm.name, self.obs_shape))
    else:
      self._frames = np.zeros((2, self.num_envs, *self.obs_shape), np.uint8)

  # -- worker processes ----------------------------------------------------------

  def _start(self, w: _Worker):
    """Starts (or restarts) worker w; returns its (observation, action) spaces."""
    self._spawn(w)
    return self._await_ready(w)

  def _spawn(self, w: _Worker) -> None:
    parent, child = self._ctx.Pipe()
    fns = self._env_fns[w.first:w.first + w.count]
    w.process = self._ctx.Process(target=_worker_main, name=f"lfa-env-worker-{w.index}",
                                  args=(child, fns, w.first, self.num_envs), daemon=True)
    w.process.start()
    child.close()  # so a dead worker reads as EOF here
    w.conn = parent

  def _await_ready(self, w: _Worker):
    reply = self._recv(w, timeout=max(self._step_timeout, 120.0))
    if reply is None or reply[0] != "ok":
      detail = reply[1] if reply is not None else "the worker died while building its envs"
      raise WorkerError(f"worker {w.index} could not build its environments:\n{detail}")
    if self._shm is not None:
      w.conn.send(("attach", self._shm.name, self.obs_shape))
    return reply[1], reply[2]

  def _recv(self, w: _Worker, timeout: float):
    """The next reply of w, or None if it died or timed out."""
    deadline = time.monotonic() + timeout
    while True:
      ready = mp.connection.wait([w.conn, w.process.sentinel], timeout=max(0.0, deadline - time.monotonic()))
      if w.conn in ready:
        try:
          return w.conn.recv()
        except (EOFError, ConnectionResetError, OSError):
          return None
      if ready:  # sentinel only: the process ended without replying
        return None
      if time.monotonic() >= deadline:
        log.warning("env worker %d sent nothing for %.0f s; presuming it hung", w.index, timeout)
        return None

  def _stop(self, w: _Worker) -> None:
    if w.process is not None and w.process.is_alive():
      w.process.kill()
    if w.process is not None:
      w.process.join(timeout=10)
    if w.conn is not None:
      w.conn.close()

  def _restart(self, w: _Worker, reason: str) -> None:
    """Replaces worker w and resets its envs with fresh seeds."""
    self.num_restarts += 1
    w.restarts += 1
    self._stop(w)
    if self.num_restarts > self._max_restarts:
      self._broken = (f"env workers failed {self.num_restarts} times (max_restarts={self._max_restarts}); "
                      f"last failure of worker {w.index}: {reason}")
      raise WorkerError(self._broken)
    log.warning("env worker %d (envs %d..%d) failed: %s; restarting it (restart %d)",
                w.index, w.first, w.first + w.count - 1, reason, self.num_restarts)
    self._start(w)
    seeds = [int(np.random.SeedSequence([self._restart_seed, i, w.restarts]).generate_state(1)[0])
             for i in range(w.first, w.first + w.count)]
    w.conn.send(("reset", seeds))
    reply = self._recv(w, timeout=max(self._step_timeout, 120.0))
    if reply is None or reply[0] != "ok":
      detail = reply[1] if reply is not None else "it died again"
      raise WorkerError(f"restarted worker {w.index} could not reset its environments:\n{detail}")
    if reply[1] is not None:
      self._frames[0, w.first:w.first + w.count] = reply[1]
    # Every env of w restarted: those inside pending ranges report it there,
    # the others on their next step.
    self._fresh[w.first:w.first + w.count] = True
    for p in self._pending:
      if w.index in p.workers:
        p.lost.add(w.index)

  @property
  def closed(self) -> bool:
    return self._closed

  @property
  def worker_pids(self) -> List[int]:
    return [w.process.pid for w in self._workers]

  # -- reset and step ------------------------------------------------------------

  def reset(self) -> np.ndarray:
    """Resets every env (the first call with `seeds`); returns u8[N, *obs_shape]."""
    if self._pending:
      raise RuntimeError("reset() with steps in flight; call step_wait() first")
    if self._broken:
      raise WorkerError(self._broken)
    seeds = self._first_seeds if not self._reset_done else [None] * self.num_envs
    if self._block is not None:
      self._frames[0] = np.stack(self._block.reset(seeds))
    else:
      for w in self._workers:
        w.conn.send(("reset", seeds[w.first:w.first + w.count]))
      for w in self._workers:
        reply = self._recv(w, timeout=max(self._step_timeout, 120.0))
        if reply is None or reply[0] != "ok":
          self._restart(w, "died during reset" if reply is None else reply[1])
          continue
        if reply[1] is not None:
          self._frames[0, w.first:w.first + w.count] = reply[1]
    self._fresh[:] = False
    self._reset_done = True
    return self._frames[0].copy()

  def step_async(self, actions: np.ndarray, lo: int = 0, hi: Optional[int] = None) -> None:
    """Sends actions[hi - lo] to envs [lo, hi)."""
    if self._closed:
      raise RuntimeError("the vector env is closed")
    if self._broken:
      raise WorkerError(self._broken)
    if not self._reset_done:
      raise RuntimeError("call reset() before stepping")
    hi = self.num_envs if hi is None else hi
    if not 0 <= lo < hi <= self.num_envs:
      raise ValueError(f"env range [{lo}, {hi}) is not inside [0, {self.num_envs})")
    actions = np.asarray(actions)
    if len(actions) != hi - lo:
      raise ValueError(f"expected {hi - lo} actions for envs [{lo}, {hi}), got {len(actions)}")
    skip = self._fresh[lo:hi].copy()
    self._fresh[lo:hi] = False
    if self._block is not None:
      p = _Pending(lo, hi, [], skip, set(), actions.copy())
      if self._executor is not None:  # one thread: jobs run in submission order
        p = p._replace(future=self._executor.submit(self._step_inprocess, p))
      self._pending.append(p)
      return
    workers = sorted(set(self._owner[lo:hi].tolist()))
    for wi in workers:
      w = self._workers[wi]
      a, b = max(lo, w.first), min(hi, w.first + w.count)
      try:
        w.conn.send(("step", a, b, actions[a - lo:b - lo], skip[a - lo:b - lo]))
      except (BrokenPipeError, OSError):
        pass  # found dead when waiting
    self._pending.append(_Pending(lo, hi, workers, skip, set()))

  def step_wait(self) -> StepResult:
    """Completes the oldest `step_async`; returns its StepResult for [lo, hi)."""
    if not self._pending:
      raise RuntimeError("step_wait() without a pending step_async()")
    p = self._pending[0]
    n = p.hi - p.lo
    reward, term, trunc = np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool)
    crashed = p.skip.copy()
    sim_s = 0.0
    if self._block is not None:
      self._pending.popleft()  # before an env's exception propagates
      reward, term, trunc, sim_s = p.future.result() if p.future is not None else self._step_inprocess(p)
      return self._result(p, reward, term, trunc, crashed, sim_s)
    for wi in p.workers:
      w = self._workers[wi]
      a, b = max(p.lo, w.first) - p.lo, min(p.hi, w.first + w.count) - p.lo
      reply = None if wi in p.lost else self._recv(w, self._step_timeout)
      if reply is None or reply[0] != "ok":
        if wi not in p.lost:
          self._restart(w, "the process died" if reply is None else reply[1])
        crashed[a:b] = True
        self._fresh[p.lo + a:p.lo + b] = False  # reported here
        continue
      _, r, te, tr, obs, finals, busy = reply
      reward[a:b], term[a:b], trunc[a:b] = r, te, tr
      sim_s += busy
      if obs is not None:
        self._frames[0, p.lo + a:p.lo + b] = obs
        for j, final in finals.items():
          self._frames[1, p.lo + a + j] = final
    self._pending.popleft()
    return self._result(p, reward, term, trunc, crashed, sim_s)

  def _result(self, p: _Pending, reward, term, trunc, crashed, sim_s: float) -> StepResult:
    done = term | trunc
    obs = self._frames[0, p.lo:p.hi].copy()
    final_obs = obs.copy()
    if done.any():
      final_obs[done] = self._frames[1, p.lo:p.hi][done]
    reward[crashed], term[crashed], trunc[crashed] = 0.0, False, False
    return StepResult(obs, reward, term, trunc, final_obs, crashed, sim_s)

  def _step_inprocess(self, p: _Pending):
    """Steps envs [p.lo, p.hi) here; returns (reward, terminated, truncated, sim_s)."""
    tick = time.perf_counter()
    n, space = p.hi - p.lo, self.single_action_space
    reward, term, trunc = np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool)
    for j in range(n):
      if p.skip[j]:
        continue
      obs, reward[j], term[j], trunc[j], final = self._block.step(
          p.lo + j, _as_env_action(space, p.actions[j]))
      self._frames[0, p.lo + j] = obs
      if final is not None:
        self._frames[1, p.lo + j] = final
    return reward, term, trunc, time.perf_counter() - tick

  def drain(self) -> None:
    """Waits out every pending step_async and discards the results."""
    if self._broken:
      self._pending.clear()
    while self._pending:
      self.step_wait()

  def step(self, actions: np.ndarray) -> StepResult:
    """Steps every env: step_async(actions) then step_wait()."""
    self.step_async(actions)
    return self.step_wait()

  # -- shutdown --------------------------------------------------------------------

  def close(self) -> None:
    if self._closed:
      return
    self._closed = True
    if self._executor is not None:
      self._executor.shutdown(wait=True)
    if self._block is not None:
      self._block.close()
    for w in self._workers:
      if w.process is None:
        continue
      try:
        while self._pending:  # drain replies so the close command is read
          self._pending.popleft()
        if w.process.is_alive():
          w.conn.send(("close",))
          w.process.join(timeout=2)
      except (BrokenPipeError, OSError):
        pass
      self._stop(w)
    if self._shm is not None:
      self._frames = None
      self._shm.close()
      self._shm.unlink()
      self._shm = None

  def __enter__(self) -> "VectorEnv":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def __del__(self):
    try:
      self.close()
    except Exception:
      pass
