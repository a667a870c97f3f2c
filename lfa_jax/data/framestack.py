"""Frame stacks for the baselines: a host-side stacker and a replay that stores single frames.

Layout. A stack of k frames [H, W, C] is one uint8 image [H, W, k * C], oldest
frame first along the channels (frame j occupies channels j*C .. (j+1)*C - 1).

Episode boundaries. At an episode start every slot of the stack holds the first
frame, so no frame of the previous episode is ever seen (the usual Atari
convention). `FrameStacker` applies this at reset, after an episode ends and
after a worker crash; `StackReplay` applies it when it rebuilds stacks from its
frames.

`StackReplay` keeps one frame per slot (k times less memory than storing stacks):
100,000 Take Cover frames are 0.9 GB, CarRacing 2.8 GB. Streams (one per env) are
rings of slots; a transition starts at a slot that has an action and whose next
slot is its successor in the same episode. When an episode ends, its true final
frame is written as a slot of its own (no action: never a transition start),
then the next episode's first frame, so truncated episodes bootstrap from the
real last observation.
"""

from __future__ import annotations

from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np

from lfa_jax.run import evaluation


def check_stack_size(k: int) -> int:
  if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
    raise ValueError(f"frame stack size must be an integer >= 1, got {k!r}")
  return int(k)


def stacked_shape(obs_shape: Sequence[int], k: int) -> tuple:
  """[H, W, C] -> [H, W, k * C]."""
  h, w, c = obs_shape
  return (int(h), int(w), int(c) * check_stack_size(k))


def to_channels(frames: np.ndarray) -> np.ndarray:
  """[..., k, H, W, C] -> [..., H, W, k * C], oldest frame first."""
  k, h, w, c = frames.shape[-4:]
  moved = np.moveaxis(frames, -4, -2)  # [..., H, W, k, C]
  return moved.reshape(*frames.shape[:-4], h, w, k * c)


class FrameStacker:
  """The last k frames of N environments, for acting.

  `reset(obs)` starts every env; `step(obs, new_episode)` pushes the frames the
  envs returned (where new_episode[i], obs[i] is the first frame of a new episode
  and fills the stack); `final(final_obs)` is the stack an ended episode would
  have seen with its true last frame (for bootstrapping a truncation).
  """

  def __init__(self, num_envs: int, obs_shape: Sequence[int], k: int):
    self.k = check_stack_size(k)
    self.frames = np.zeros((num_envs, self.k, *obs_shape), np.uint8)

  def reset(self, obs: np.ndarray) -> np.ndarray:
    self.frames[:] = obs[:, None]
    return self.stacks()

  def step(self, obs: np.ndarray, new_episode: np.ndarray) -> np.ndarray:
    self.frames[:, :-1] = self.frames[:, 1:].copy()
    self.frames[:, -1] = obs
    if np.any(new_episode):
      self.frames[new_episode] = obs[new_episode][:, None]
    return self.stacks()

  def final(self, final_obs: np.ndarray) -> np.ndarray:
    frames = np.concatenate([self.frames[:, 1:], final_obs[:, None]], axis=1)
    return to_channels(frames)

  def stacks(self) -> np.ndarray:
    """u8[N, H, W, k * C]."""
    return to_channels(self.frames)


class Transitions(NamedTuple):
  """A replay batch: obs, next_obs u8[B, H, W, k*C]; actions [B] int32 or [B, A] f32; rewards, terminated f32[B]."""
  obs: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  terminated: np.ndarray
  next_obs: np.ndarray


class StackReplay:
  """A ring of single frames per env stream that serves k-frame stacks (see the module docstring)."""

  def __init__(self, capacity: int, num_streams: int, obs_shape: Sequence[int], k: int,
               action_shape: Sequence[int] = (), action_dtype=np.int32):
    self.k = check_stack_size(k)
    if capacity < num_streams * (self.k + 2):
      raise ValueError(f"replay capacity {capacity} is too small for {num_streams} streams of {self.k}-stacks")
    self.num_streams = int(num_streams)
    self.slots = int(capacity) // self.num_streams
    shape = (self.num_streams, self.slots)
    self.frames = np.zeros((*shape, *obs_shape), np.uint8)
    self.actions = np.zeros((*shape, *action_shape), action_dtype)
    self.rewards = np.zeros(shape, np.float32)
    self.terminated = np.zeros(shape, bool)
    self.is_first = np.zeros(shape, bool)
    self.valid = np.zeros(shape, bool)  # slot starts a transition: it has an action and a successor
    self.pos = np.zeros(self.num_streams, np.int64)  # next slot to write, per stream
    self.count = np.zeros(self.num_streams, np.int64)  # slots written (up to `slots`)
    self._started = False

  def __len__(self) -> int:
    """Transitions available for sampling."""
    return int(self.valid.sum())

  @property
  def nbytes(self) -> int:
    return sum(a.nbytes for a in (self.frames, self.actions, self.rewards, self.terminated, self.is_first, self.valid))

  def _write(self, s: int, frame: np.ndarray, first: bool) -> None:
    j = self.pos[s]
    self.frames[s, j] = frame
    self.is_first[s, j] = first
    self.valid[s, j] = False
    # Slots whose stack looked back through the overwritten slot lose their history.
    later = (j + 1 + np.arange(self.k - 1)) % self.slots
    self.valid[s, later[~self.is_first[s, later].cumsum().astype(bool)]] = False
    self.pos[s] = (j + 1) % self.slots
    self.count[s] = min(self.count[s] + 1, self.slots)

  def last_slot(self, s: int) -> int:
    """The slot of stream s written last."""
    return int((self.pos[s] - 1) % self.slots)

  def start(self, obs: np.ndarray) -> None:
    """First frames u8[N, H, W, C] of every stream (at reset or resume)."""
    for s in range(self.num_streams):
      self._write(s, obs[s], True)
    self._started = True

  def add(self, actions: np.ndarray, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
          obs: np.ndarray, final_obs: np.ndarray, crashed: np.ndarray) -> None:
    """One vector step: the actions taken on the last frames and what the envs returned.

    obs is the frame to act on next (a reset frame where the episode ended or the env
    crashed); final_obs the true last frame where terminated | truncated.
    """
    if not self._started:
      raise RuntimeError("call start(obs) before add()")
    for s in range(self.num_streams):
      j = self.last_slot(s)
      if crashed[s]:  # the action was never applied: no transition, a fresh episode
        self._write(s, obs[s], True)
        continue
      self.actions[s, j] = actions[s]
      self.rewards[s, j] = rewards[s]
      self.terminated[s, j] = terminated[s]
      done = bool(terminated[s] or truncated[s])
      self._write(s, final_obs[s] if done else obs[s], False)
      self.valid[s, j] = True
      if done:
        self._write(s, obs[s], True)

  def _stack(self, s: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Stacks ending at slots (s, j), clamped at episode starts: u8[B, H, W, k*C]."""
    idx = [j]
    for _ in range(self.k - 1):
      prev = idx[-1]
      idx.append(np.where(self.is_first[s, prev], prev, (prev - 1) % self.slots))
    idx = np.stack(idx[::-1], axis=1)  # [B, k], oldest first
    return to_channels(self.frames[s[:, None], idx])

  def sample(self, rng: np.random.Generator, batch: int) -> Transitions:
    flat = np.flatnonzero(self.valid.ravel())
    if flat.size == 0:
      raise ValueError("the replay holds no transitions yet")
    pick = flat[rng.integers(flat.size, size=batch)]
    s, j = np.divmod(pick, self.slots)
    nxt = (j + 1) % self.slots
    return Transitions(self._stack(s, j), self.actions[s, j], self.rewards[s, j],
                       self.terminated[s, j].astype(np.float32), self._stack(s, nxt))

  def state_dict(self) -> Mapping[str, np.ndarray]:
    return {"frames": self.frames, "actions": self.actions, "rewards": self.rewards,
            "terminated": self.terminated, "is_first": self.is_first, "valid": self.valid,
            "pos": self.pos, "count": self.count}

  def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
    for name, value in state.items():
      target = getattr(self, name)
      if np.shape(value) != target.shape:
        raise ValueError(f"replay field {name} has shape {np.shape(value)}, expected {target.shape}")
      target[...] = value
    # The envs start new episodes on resume; the last slot of each stream has no successor.
    for s in range(self.num_streams):
      self.valid[s, self.last_slot(s)] = False


class StackPolicy:
  """A frame-stack policy for `lfa_jax.run.evaluation.run_episodes`: `act_fn(params, stacks u8[K, H, W, k*C])`
  -> actions, on the last k frames of each episode. `action_spec` (`nets.ActionSpec`) is how its
  actions reach the env: continuous clipped to the bounds, discrete shifted by the space's start."""

  def __init__(self, act_fn: Callable, params, k: int, action_spec):
    self.act_fn, self.params, self.k = act_fn, params, k
    self.action_spec = action_spec

  def start(self, obs: np.ndarray):
    stacker = FrameStacker(len(obs), obs.shape[1:], self.k)
    return stacker, stacker.reset(obs)

  def act(self, state, obs: np.ndarray, t: int):
    _, stacks = state
    actions = np.asarray(self.act_fn(self.params, stacks))
    return actions, actions

  def advance(self, state, out, actions: np.ndarray, obs: np.ndarray):
    stacker, _ = state
    return stacker, stacker.step(obs, np.zeros(len(obs), bool))


def evaluate_stacked(act_fn: Callable, params, env_fn: Callable[[int], object], seeds: Sequence[int], k: int,
                     action_spec, max_steps: int = 100_000) -> np.ndarray:
  """One deterministic episode per seed of a frame-stack policy (`StackPolicy`), stepped as one batch."""
  return evaluation.run_episodes(StackPolicy(act_fn, params, k, action_spec), env_fn, seeds, max_steps)
