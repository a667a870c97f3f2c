"""The host actor: N environments in worker processes feeding a jitted policy.

The actor owns environments and numpy; the learner owns device arrays; they
meet at fixed-shape `ActorRollout`s. The learner hands over its jitted
acting function

  act_fn(params, obs_u8[n, H, W, C], prev_mu f32[n, D], prev_action, is_first bool[n],
         noise_scale f32[], key) -> ActOutput(action, logp f32[n], value f32[n],
                                             mu f32[n, D], zhat f32[n, D])

with ActOutput = `networks.ActOutput` (importable from here too), and prev_action /
action f32[n, A] (continuous) or int32[n] (discrete), as `networks.ActionSpec`
describes them. The actor calls it with fixed shapes only (n = N / env_groups),
passes noise_scale as a float32 array and executes the returned action, continuous
actions clipped to the Box bounds. Both are stored: `actions` as sampled (unclipped; its logp is
the one PPO needs) and `env_actions` as executed (clipped), which is what the
replay and the predictor see. It feeds back prev_mu <- mu and prev_action <- the
executed action per env. At an episode start is_first is True, and the act_fn
sets zhat = mu.

Recurrent predictors (variant rnn_pred). With `carry_dim > 0` the actor also
keeps a float32 carry [N, carry_dim] per env, calls
act_fn(..., key, carry=carry[n]) and stores the returned `ActOutput.carry` for
the env's next step (and for the bootstrap of its true final observation).
It never resets the carry itself: act_fn zeroes it where is_first is True.

Acting overlaps simulation: the N envs form `env_groups` contiguous groups, and
while the workers step one group the actor runs act_fn on another.

Modes. 'sync': `collect(params, noise_scale, key)` returns a rollout collected
entirely with `params` (strictly on-policy). 'pipelined': a background thread
collects rollout k+1 while the learner trains on rollout k. Rollout k is
collected with the newest params the actor holds, and the thread waits until it
holds the params of update k-1 (counting `update_params` calls from 0), so a
rollout lags the learner's newest params by at most one update; the version
used is recorded in `timing.params_version`.

Faults. When a worker process dies or hangs, its envs are restarted with fresh
seeds (see `lfa_jax.envs.vector`). The step t whose transition was lost is kept in
the rollout with crashed[t] = True and labelled as an episode cut by
truncation at the last good observation obs[t]: reward 0, terminated False,
truncated True and final_values[t] = values[t] (the value of that last good
observation). Step t+1 is the first step of a fresh episode (is_first True). A
cut episode is not reported in episode_return/length. `rollout_targets` gives
step t advantage 0 (so step t-1 bootstraps from V(obs[t])) and mask 0: the
learner leaves it out of PPO and of the policy samples of the representation
update; the replay forms no pair from it (obs[t+1] starts an episode).

Worker processes start with the 'spawn' method (fork is unsafe beside JAX's
threads), so a script that builds an Actor with num_workers > 0 must keep its
work under `if __name__ == "__main__":`, and env_fns must be picklable.

Stage 1 pre-training uses `collect_random(num_steps)`: uniform actions from a
numpy Generator seeded by `seed`, no act_fn call. Going from random to policy
acting resets every env, so no latent chain starts from an unseen prev_mu.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from typing import Callable, List, NamedTuple, Optional, Sequence, Tuple

import jax
import numpy as np

from lfa_jax import envs as envs_lib
from lfa_jax.nets import networks as nets
from lfa_jax.nets.networks import ActOutput
from lfa_jax.envs.vector import EnvFn, VectorEnv
from lfa_jax.run import seeds as seeds_lib

log = logging.getLogger(__name__)


class ActorTiming(NamedTuple):
  """Where the time of one rollout went; float32 / int32 scalars.

  Attributes:
    wall_s: wall-clock seconds to collect the rollout.
    env_s: seconds blocked on the workers (env steps not hidden behind acting).
    sim_s: seconds the workers spent inside env.step / env.reset (summed over
      workers; with W workers up to W * wall_s).
    act_s: seconds in act_fn calls, device-to-host copies included.
    actor_wait_s: seconds the actor thread waited for new params (pipelined).
    learner_wait_s: seconds `get()` blocked until this rollout was ready.
    params_version: the `update_params` count of the params used (sync: 0).
    restarts: worker restarts during the rollout.
  """
  wall_s: np.ndarray
  env_s: np.ndarray
  sim_s: np.ndarray
  act_s: np.ndarray
  actor_wait_s: np.ndarray
  learner_wait_s: np.ndarray
  params_version: np.ndarray
  restarts: np.ndarray


class ActorRollout(NamedTuple):
  """T steps of N envs, time-major; a pytree of fixed-shape numpy arrays. `collect_random` (Stage 1's
  uniform random actions) fills the env fields only and leaves the policy's (logp to noise_std) None;
  a policy rollout (`collect`, `get`) fills them all.

  Step t: obs[t] is observed, actions[t] taken, and the transition t -> t+1
  gives rewards[t], terminated[t], truncated[t].

  Attributes (the env's):
    obs: u8[T, N, *obs_shape], observation at step t, before acting.
    actions: f32[T, N, A] (unclipped) | int32[T, N], the action act_fn returned
      (or the random one); PPO's logp is of this one.
    rewards: f32[T, N].
    terminated: bool[T, N], transition t -> t+1 reached a terminal state.
    truncated: bool[T, N], the episode was cut after step t (time limit, or a
      worker fault: see `crashed`).
    is_first: bool[T, N], obs[t] starts an episode.
    crashed: bool[T, N], step t's transition was lost to a worker fault.
    last_obs: u8[N, *obs_shape], the observation after step T-1 (obs[0] of the next rollout).
    episode_return: f32[T, N], return of the episode that ended at step t
      (terminated or truncated, not crashed); 0 elsewhere.
    episode_length: int32[T, N], its length in steps; 0 where none ended.
    timing: ActorTiming.
  Attributes (the policy's):
    logp: f32[T, N], log-probability of actions[t] under the acting policy.
    values: f32[T, N], V(obs[t]).
    mu: f32[T, N, D], encoder mean of obs[t].
    zhat: f32[T, N, D], predicted latent fed to the policy at step t.
    final_values: f32[T, N], where truncated[t]: the value of the true final
      observation of the episode (act_fn on it with prev_mu = mu[t],
      prev_action = env_actions[t], is_first False), or values[t] where crashed;
      0 elsewhere.
    last_value: f32[N], V of last_obs (bootstrap).
    start_prev_mu: f32[N, D], prev_mu fed to act_fn at step 0.
    start_prev_action: the prev_action fed at step 0, [N, A] | [N].
    env_actions: the action the env executed, like `actions` but continuous
      ones clipped to the Box bounds; the replay and the predictor's
      prev_action take this one.
    noise_std: f32[T, N], the exploration noise std act_fn was called with
      (0 for discrete actions, which take no noise).
  """
  obs: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  terminated: np.ndarray
  truncated: np.ndarray
  is_first: np.ndarray
  crashed: np.ndarray
  last_obs: np.ndarray
  episode_return: np.ndarray
  episode_length: np.ndarray
  timing: ActorTiming
  logp: Optional[np.ndarray] = None
  values: Optional[np.ndarray] = None
  mu: Optional[np.ndarray] = None
  zhat: Optional[np.ndarray] = None
  final_values: Optional[np.ndarray] = None
  last_value: Optional[np.ndarray] = None
  start_prev_mu: Optional[np.ndarray] = None
  start_prev_action: Optional[np.ndarray] = None
  env_actions: Optional[np.ndarray] = None
  noise_std: Optional[np.ndarray] = None

  def episodes(self) -> List[Tuple[float, int]]:
    """(return, length) of each episode that finished in this rollout, in time order."""
    t, n = np.nonzero(self.episode_length)
    return [(float(self.episode_return[i, j]), int(self.episode_length[i, j])) for i, j in zip(t, n)]

  def replay_inputs(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(obs, env_actions, is_first) for `ReplayBuffer.add`: the predictor learns the executed actions."""
    if self.env_actions is None:
      raise ValueError("this rollout has no env_actions; the replay needs the executed (clipped) actions")
    return self.obs, self.env_actions, self.is_first


class GaeInputs(NamedTuple):
  """Per-step inputs of GAE for one rollout.

  delta_t = rewards[t] + discounts[t] * values[t+1] - values[t];
  A_t = delta_t + lam * discounts[t] * A_{t+1}.
  """
  rewards: np.ndarray  # f32[T, N]
  discounts: np.ndarray  # f32[T, N]
  values: np.ndarray  # f32[T + 1, N]
  mask: Optional[np.ndarray] = None  # f32[T, N]: 0 at crashed steps, to leave out of the losses


def rollout_targets(rollout: ActorRollout, gamma: float) -> GaeInputs:
  """GAE inputs that never cross an episode end and bootstrap truncations.

    rewards'  = rewards + gamma * final_values * (truncated & ~terminated)
    discounts = gamma * (1 - (terminated | truncated))
    values    = concat(values, last_value[None])          # [T + 1, N]

  An episode end zeroes the discount, so values[t+1] (the next episode's first
  observation) never leaks into step t; a truncated episode instead gets the
  value of its true final observation through the reward.

  A crashed step t (its transition is lost) gets rewards' = values[t], so its
  advantage is 0 and step t-1's GAE stops at V(obs[t]), and mask 0, so the
  losses leave it out. (A truncation there would add (gamma - 1) V(obs[t]).)
  """
  cut = rollout.truncated & ~rollout.terminated
  rewards = rollout.rewards + gamma * rollout.final_values * cut
  crashed = np.asarray(rollout.crashed, bool)
  rewards = np.where(crashed, rollout.values, rewards)
  discounts = gamma * (1.0 - (rollout.terminated | rollout.truncated | crashed))
  values = np.concatenate([rollout.values, rollout.last_value[None]], axis=0)
  return GaeInputs(rewards.astype(np.float32), discounts.astype(np.float32), values.astype(np.float32),
                   (~crashed).astype(np.float32))


# -- action spaces ---------------------------------------------------------------------


def _bounds(spec: nets.ActionSpec) -> Tuple[np.ndarray, np.ndarray]:
  """A continuous spec's (low, high) as float32 [A]."""
  return np.asarray(spec.low, np.float32), np.asarray(spec.high, np.float32)


def executed_actions(spec: nets.ActionSpec, action: np.ndarray) -> np.ndarray:
  """The executed action in the stored form (`ActionSpec.clip`): continuous clipped to the bounds, discrete as is."""
  return spec.clip(action)


def to_env_actions(spec: nets.ActionSpec, action: np.ndarray) -> np.ndarray:
  """What the env executes (`ActionSpec.to_env`): continuous clipped to the bounds, discrete shifted by start."""
  return spec.to_env(action)


# -- the actor -------------------------------------------------------------------------


class _Failure(NamedTuple):
  error: BaseException


def _split_keys(key, count: int):
  """`count` keys from `key`, indexable on the host without a dispatch each."""
  keys = jax.random.split(key, count)
  if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
    return list(keys)
  return np.asarray(keys)


class Actor:
  """Collects fixed-shape rollouts from N envs with the learner's act_fn.

  Args:
    env_fns: zero-argument env constructors (picklable when num_workers > 0),
      e.g. functools.partial(make_env, name, seed=s). Observations must be a
      uint8 Box; actions Discrete or a bounded 1-d Box.
    act_fn: the learner's jitted acting function (module docstring).
    rollout_len: T, steps per env per rollout.
    num_workers: env worker processes (0: step the envs in this process).
    env_thread: with num_workers=0, step the envs on a background thread so
      stepping overlaps acting where the simulator releases the GIL (ViZDoom).
    seed: seeds the random-policy actions and the restart seeds of envs; the
      envs' own first resets are seeded by env_fns.
    mode: 'sync' (`collect`) or 'pipelined' (`update_params` / `get`).
    queue_size: finished rollouts the pipelined thread may hold ahead.
    latent_dim: D, the width of prev_mu.
    carry_dim: width of the recurrent carry act_fn takes and returns (rnn_pred:
      `lfa_jax.nets.networks.carry_dim(config)`); 0 for a feedforward act_fn.
    env_groups: groups of envs stepped while acting on another; None picks 2
      when N is even and stepping can overlap acting (worker processes or
      env_thread), else 1. Must divide N.
    start_method, shared_memory, step_timeout, max_restarts: see VectorEnv.
  """

  def __init__(self, env_fns: Sequence[EnvFn], act_fn: Callable, rollout_len: int, *,
               num_workers: int = 1, env_thread: bool = True, seed: int = 0, mode: str = "sync",
               queue_size: int = 1,
               latent_dim: int = 32, carry_dim: int = 0, env_groups: Optional[int] = None,
               start_method: str = "spawn",
               shared_memory: bool = True, step_timeout: float = 60.0, max_restarts: int = 100):
    if mode not in ("sync", "pipelined"):
      raise ValueError(f"mode must be 'sync' or 'pipelined', got {mode!r}")
    if rollout_len < 1:
      raise ValueError(f"rollout_len must be >= 1, got {rollout_len}")
    if queue_size < 1:
      raise ValueError(f"queue_size must be >= 1, got {queue_size}")
    num_envs = len(env_fns)
    if env_groups is None:
      env_groups = 2 if (num_workers > 0 or env_thread) and num_envs % 2 == 0 else 1
    if env_groups < 1 or num_envs % env_groups:
      raise ValueError(f"env_groups ({env_groups}) must divide the number of envs ({num_envs})")
    self.act_fn = act_fn
    self.rollout_len = int(rollout_len)
    self.num_envs = num_envs
    self.mode = mode
    self.latent_dim = int(latent_dim)
    self.carry_dim = int(carry_dim)
    self._rng = np.random.default_rng(seed)
    size = num_envs // env_groups
    self._groups = [(g * size, (g + 1) * size) for g in range(env_groups)]
    self.vec = VectorEnv(env_fns, num_workers, thread=env_thread, restart_seed=seed,
                         start_method=start_method,
                         shared_memory=shared_memory, step_timeout=step_timeout,
                         max_restarts=max_restarts)
    self.obs_shape = self.vec.obs_shape
    self.action_spec = nets.ActionSpec.from_space(self.vec.single_action_space)
    self._state = None  # None, 'random' or 'policy': what the env state was last used for
    self._obs = None  # u8[N, *obs_shape], the observation to act on next
    self._is_first = np.ones(num_envs, bool)
    self._prev_mu = np.zeros((num_envs, self.latent_dim), np.float32)
    self._prev_action = np.zeros((num_envs, *self.action_spec.shape), self.action_spec.dtype)
    self._carry = np.zeros((num_envs, self.carry_dim), np.float32)  # act_fn's carry after the env's last step
    self._ep_return = np.zeros(num_envs, np.float64)
    self._ep_length = np.zeros(num_envs, np.int64)
    self._checked = False
    # pipelined mode
    self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
    self._cond = threading.Condition()
    self._latest = None  # (params, noise_scale, key, version)
    self._thread: Optional[threading.Thread] = None
    self._stop = threading.Event()
    self._thread_waiting = False
    self._closed = False

  # -- environment state -----------------------------------------------------------------

  def _begin(self, state: str) -> None:
    """Resets the envs on first use and when policy acting follows random acting."""
    if self._state is None or (state == "policy" and self._state != "policy"):
      self._obs = self.vec.reset()
      self._is_first[:] = True
      self._prev_mu[:] = 0
      self._prev_action[:] = 0
      self._carry[:] = 0
      self._ep_return[:] = 0
      self._ep_length[:] = 0
    self._state = state

  def _account(self, lo: int, hi: int, t: int, res, episode_return, episode_length) -> np.ndarray:
    """Episode bookkeeping of envs [lo, hi) at step t; returns next is_first."""
    done = (res.terminated | res.truncated) & ~res.crashed
    self._ep_return[lo:hi] += res.reward
    self._ep_length[lo:hi] += 1
    episode_return[t, lo:hi][done] = self._ep_return[lo:hi][done]
    episode_length[t, lo:hi][done] = self._ep_length[lo:hi][done]
    ended = done | res.crashed
    self._ep_return[lo:hi][ended] = 0
    self._ep_length[lo:hi][ended] = 0
    return ended

  # -- random policy (Stage 1) -----------------------------------------------------------

  def _random_actions(self) -> np.ndarray:
    spec = self.action_spec
    if not spec.discrete:
      return self._rng.uniform(*_bounds(spec), (self.num_envs, *spec.shape)).astype(np.float32)
    return self._rng.integers(0, spec.size, self.num_envs).astype(np.int32)

  def collect_random(self, num_steps: int) -> ActorRollout:
    """Steps every env ceil(num_steps / N) times with uniform random actions.

    Successive calls continue the same episodes, so a long Stage-1 collection
    can be taken in chunks and added to the replay buffer one at a time.
    """
    self._check_idle()
    T = -(-int(num_steps) // self.num_envs)
    if T < 1:
      raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    start, restarts0 = time.perf_counter(), self.vec.num_restarts
    self._begin("random")
    N, spec = self.num_envs, self.action_spec
    obs = np.empty((T, N, *self.obs_shape), np.uint8)
    actions = np.empty((T, N, *spec.shape), spec.dtype)
    rewards = np.zeros((T, N), np.float32)
    terminated, truncated, crashed = (np.zeros((T, N), bool) for _ in range(3))
    is_first = np.zeros((T, N), bool)
    episode_return, episode_length = np.zeros((T, N), np.float32), np.zeros((T, N), np.int32)
    env_s = sim_s = 0.0
    for t in range(T):
      obs[t], is_first[t] = self._obs, self._is_first
      actions[t] = self._random_actions()
      tick = time.perf_counter()
      res = self.vec.step(to_env_actions(spec, actions[t]))
      env_s += time.perf_counter() - tick
      sim_s += res.sim_s
      rewards[t], terminated[t], crashed[t] = res.reward, res.terminated, res.crashed
      truncated[t] = res.truncated | res.crashed
      self._is_first = self._account(0, N, t, res, episode_return, episode_length)
      self._obs = res.obs
    wall = time.perf_counter() - start
    timing = _timing(wall, env_s, sim_s, 0.0, 0.0, 0, self.vec.num_restarts - restarts0)
    return ActorRollout(obs, actions, rewards, terminated, truncated, is_first, crashed,
                        self._obs.copy(), episode_return, episode_length, timing)

  # -- policy rollouts -------------------------------------------------------------------

  def _check_output(self, out, n: int) -> None:
    spec, D = self.action_spec, self.latent_dim
    want = {"action": (n, *spec.shape), "logp": (n,), "value": (n,), "mu": (n, D), "zhat": (n, D)}
    if self.carry_dim:
      want["carry"] = (n, self.carry_dim)
    for name, shape in want.items():
      got = np.shape(getattr(out, name))
      if got != shape:
        raise ValueError(f"act_fn returned {name} of shape {got}; expected {shape} "
                         f"(n={n} envs per call, latent_dim={D}, action shape {spec.shape})")
    kind = np.asarray(out.action).dtype.kind
    if spec.discrete == (kind == "f"):
      raise TypeError(f"act_fn returned {np.asarray(out.action).dtype} actions for a {spec.kind} action space")
    self._checked = True

  def _act_fn(self, params, obs, prev_mu, prev_action, is_first, noise, key, lo: int, hi: int):
    """act_fn for envs [lo, hi), with their carry when the predictor is recurrent."""
    if self.carry_dim:
      return self.act_fn(params, obs, prev_mu, prev_action, is_first, noise, key, carry=self._carry[lo:hi])
    return self.act_fn(params, obs, prev_mu, prev_action, is_first, noise, key)

  def _collect(self, params, noise_scale, key, version: int) -> ActorRollout:
    """One rollout with `params` (see ActorRollout)."""
    start, restarts0 = time.perf_counter(), self.vec.num_restarts
    self._begin("policy")
    T, N, D, spec, G = self.rollout_len, self.num_envs, self.latent_dim, self.action_spec, len(self._groups)
    noise = np.asarray(noise_scale, np.float32)
    if noise.shape != ():
      raise ValueError(f"noise_scale must be a scalar, got shape {noise.shape}")
    keys = _split_keys(key, T * G + G)
    obs = np.empty((T, N, *self.obs_shape), np.uint8)
    actions = np.empty((T, N, *spec.shape), spec.dtype)
    env_actions = np.empty((T, N, *spec.shape), spec.dtype)
    rewards, logp, values, final_values = (np.zeros((T, N), np.float32) for _ in range(4))
    terminated, truncated, crashed, is_first = (np.zeros((T, N), bool) for _ in range(4))
    mu, zhat = np.empty((T, N, D), np.float32), np.empty((T, N, D), np.float32)
    episode_return, episode_length = np.zeros((T, N), np.float32), np.zeros((T, N), np.int32)
    start_prev_mu, start_prev_action = self._prev_mu.copy(), self._prev_action.copy()
    obs[0], is_first[0] = self._obs, self._is_first
    act_s = env_s = sim_s = 0.0

    def act(g: int, t: int):
      """act_fn on group g at step t; sends its actions to the workers."""
      nonlocal act_s
      lo, hi = self._groups[g]
      tick = time.perf_counter()
      out = self._act_fn(params, obs[t, lo:hi], self._prev_mu[lo:hi], self._prev_action[lo:hi],
                         is_first[t, lo:hi], noise, keys[t * G + g], lo, hi)
      fields = ActOutput._fields if self.carry_dim else ActOutput._fields[:-1]
      out = ActOutput(*(np.asarray(getattr(out, f)) for f in fields))  # cheaper than device_get
      if not self._checked:
        self._check_output(out, hi - lo)
      if self.carry_dim:  # the carry after step t: used by step t+1 and by the bootstrap at step t
        self._carry[lo:hi] = out.carry
      action = np.asarray(out.action, spec.dtype)
      env_actions[t, lo:hi] = executed_actions(spec, action)
      self.vec.step_async(to_env_actions(spec, action), lo, hi)
      actions[t, lo:hi], logp[t, lo:hi], values[t, lo:hi] = action, out.logp, out.value
      mu[t, lo:hi], zhat[t, lo:hi] = out.mu, out.zhat
      act_s += time.perf_counter() - tick

    def record(g: int, t: int, res) -> None:
      """Stores the step result of group g at step t and moves its envs on."""
      nonlocal act_s
      lo, hi = self._groups[g]
      rewards[t, lo:hi], terminated[t, lo:hi], crashed[t, lo:hi] = res.reward, res.terminated, res.crashed
      truncated[t, lo:hi] = res.truncated | res.crashed
      final_values[t, lo:hi][res.crashed] = values[t, lo:hi][res.crashed]
      cut = res.truncated & ~res.terminated & ~res.crashed
      if cut.any():  # bootstrap from the true final observation
        tick = time.perf_counter()
        out = self._act_fn(params, res.final_obs, mu[t, lo:hi], env_actions[t, lo:hi],
                           np.zeros(hi - lo, bool), noise, keys[t * G + g], lo, hi)
        final_values[t, lo:hi][cut] = np.asarray(out.value)[cut]
        act_s += time.perf_counter() - tick
      self._prev_mu[lo:hi], self._prev_action[lo:hi] = mu[t, lo:hi], env_actions[t, lo:hi]
      ended = self._account(lo, hi, t, res, episode_return, episode_length)
      if t + 1 < T:
        obs[t + 1, lo:hi], is_first[t + 1, lo:hi] = res.obs, ended
      else:
        self._obs[lo:hi], self._is_first[lo:hi] = res.obs, ended

    try:
      for g in range(G):
        act(g, 0)
      for t in range(T):
        for g in range(G):
          tick = time.perf_counter()
          res = self.vec.step_wait()
          env_s += time.perf_counter() - tick
          sim_s += res.sim_s
          record(g, t, res)
          if t + 1 < T:
            act(g, t + 1)
      tick = time.perf_counter()
      last = [self._act_fn(params, self._obs[lo:hi], self._prev_mu[lo:hi], self._prev_action[lo:hi],
                           self._is_first[lo:hi], noise, keys[T * G + g], lo, hi)
              for g, (lo, hi) in enumerate(self._groups)]
      last_value = np.concatenate([np.asarray(out.value, np.float32) for out in last])
      act_s += time.perf_counter() - tick
    except BaseException:
      # Steps still in flight would answer the next rollout's waits: wait them
      # out, and start the next rollout from freshly reset envs.
      self._state = None
      if not self.vec.closed:
        self.vec.drain()
      raise
    wall = time.perf_counter() - start
    timing = _timing(wall, env_s, sim_s, act_s, 0.0, version, self.vec.num_restarts - restarts0)
    return ActorRollout(obs, actions, rewards, terminated, truncated, is_first, crashed, self._obs.copy(),
                        episode_return, episode_length, timing, logp=logp, values=values, mu=mu, zhat=zhat,
                        final_values=final_values, last_value=last_value, start_prev_mu=start_prev_mu,
                        start_prev_action=start_prev_action, env_actions=env_actions,
                        noise_std=np.full((T, N), 0.0 if spec.discrete else noise, np.float32))

  def collect(self, params, noise_scale, key) -> ActorRollout:
    """Sync mode: one rollout of T steps of every env, all acted with `params`."""
    if self.mode != "sync":
      raise RuntimeError("collect() is for mode='sync'; use update_params()/get() when pipelined")
    self._check_idle()
    return self._collect(params, noise_scale, key, 0)

  # -- pipelined mode --------------------------------------------------------------------

  def update_params(self, params, noise_scale, key) -> None:
    """Pipelined mode: hands the actor new params (and noise scale and key).

    The first call starts the collecting thread. Rollout k uses the newest
    params held when it starts, waiting for update k-1 if need be; its key is
    fold_in(key of those params, k), so a params version acted with twice
    (rollouts 0 and 1) never repeats its noise.
    """
    if self.mode != "pipelined":
      raise RuntimeError("update_params() is for mode='pipelined'; use collect() in sync mode")
    if self._closed:
      raise RuntimeError("the actor is closed")
    with self._cond:
      version = 0 if self._latest is None else self._latest[3] + 1
      self._latest = (params, np.asarray(noise_scale, np.float32), key, version)
      self._cond.notify_all()
    if self._thread is None:
      self._thread = threading.Thread(target=self._run, name="lfa-actor", daemon=True)
      self._thread.start()

  def _run(self) -> None:
    k = 0
    try:
      while not self._stop.is_set():
        tick = time.perf_counter()
        with self._cond:
          self._thread_waiting = True
          while not self._stop.is_set() and self._latest[3] < k - 1:
            self._cond.wait(timeout=0.5)
          self._thread_waiting = False
          if self._stop.is_set():
            return
          params, noise, key, version = self._latest
        waited = time.perf_counter() - tick
        rollout = self._collect(params, noise, jax.random.fold_in(key, k), version)
        rollout = rollout._replace(timing=rollout.timing._replace(actor_wait_s=np.float32(waited)))
        while not self._stop.is_set():
          try:
            self._queue.put(rollout, timeout=0.5)
            break
          except queue.Full:
            continue
        k += 1
    except BaseException as e:  # handed to the learner by get()
      log.exception("actor thread failed")
      self._queue.put(_Failure(e))

  def get(self, timeout: Optional[float] = None) -> ActorRollout:
    """Pipelined mode: the next rollout, blocking until it is ready."""
    if self.mode != "pipelined":
      raise RuntimeError("get() is for mode='pipelined'; use collect() in sync mode")
    if self._thread is None:
      raise RuntimeError("call update_params(params, noise_scale, key) before get()")
    tick = time.perf_counter()
    deadline = None if timeout is None else tick + timeout
    while True:
      try:
        item = self._queue.get(timeout=0.05)
        break
      except queue.Empty:
        if not self._thread.is_alive():
          raise RuntimeError("the actor thread has stopped")
        with self._cond:
          starved = self._thread_waiting and self._queue.empty()
        if starved:
          raise RuntimeError("get() would wait forever: the actor needs the params of the last "
                             "update first; call update_params() after each training step")
        if deadline is not None and time.perf_counter() > deadline:
          raise TimeoutError(f"no rollout within {timeout} s")
    if isinstance(item, _Failure):
      raise RuntimeError("the actor thread failed") from item.error
    waited = np.float32(time.perf_counter() - tick)
    return item._replace(timing=item.timing._replace(learner_wait_s=waited))

  # -- lifetime --------------------------------------------------------------------------

  def _check_idle(self) -> None:
    if self._closed:
      raise RuntimeError("the actor is closed")
    if self._thread is not None:
      raise RuntimeError("the pipelined actor thread owns the envs; collect nothing else meanwhile")

  def close(self) -> None:
    """Stops the pipelined thread and the env workers."""
    if self._closed:
      return
    self._closed = True
    self._stop.set()
    with self._cond:
      self._cond.notify_all()
    if self._thread is not None:
      while self._thread.is_alive():
        try:  # unblock a pending put
          self._queue.get_nowait()
        except queue.Empty:
          pass
        self._thread.join(timeout=0.1)
    self.vec.close()

  def __enter__(self) -> "Actor":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def _timing(wall: float, env_s: float, sim_s: float, act_s: float, actor_wait_s: float,
            version: int, restarts: int) -> ActorTiming:
  f = np.float32
  return ActorTiming(f(wall), f(env_s), f(sim_s), f(act_s), f(actor_wait_s), f(0.0),
                     np.int32(version), np.int32(restarts))


# ----------------------------------------------------------------------------- the run-length planner

def measure_envs(config, learner, params, timings, repeats: int) -> None:
  """The planner's env timings (`lfa_jax.run.plan.Timings`, filled in place): random-policy chunks
  through the Actor; with a `learner`, also a policy rollout of `params`."""
  t = config.train
  env_fn = envs_lib.make_env_fn(config)
  env_fns = [functools.partial(env_fn, seeds_lib.train_env_seed(config, i)) for i in range(t.num_envs)]
  size = int(t.num_envs * t.rollout_len)
  with Actor(env_fns, learner.act if learner else None, int(t.rollout_len),
             num_workers=int(t.env_workers), seed=int(config.seed), mode="sync",
             latent_dim=int(config.net.latent_dim), carry_dim=nets.carry_dim(config)) as actor:
    chunks = [actor.collect_random(size) for _ in range(max(2, repeats + 1))][1:]  # the first starts the envs
    timings.random_chunk_s = float(np.median([float(c.timing.wall_s) for c in chunks]))
    timings.env_step_ms = 1000 * float(np.median([float(c.timing.sim_s) / size for c in chunks]))
    lengths = [n for c in chunks for _, n in c.episodes()]
    timings.random_episode_len = float(np.mean(lengths)) if lengths else None
    if learner is None:
      return
    key = jax.random.PRNGKey(0)
    noise = np.float32(t.noise_start)
    walls = [float(actor.collect(params, noise, key).timing.wall_s) for _ in range(max(2, repeats + 1))][1:]
    timings.rollout_s = float(np.median(walls))
