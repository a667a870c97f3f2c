"""A tiny pixel environment whose single frame does not reveal the motion.

A bright square slides horizontally across a dark [H, W, 1] uint8 image at a
constant speed, bouncing off the side walls. Each step the agent guesses which
way the square is heading in the frame it sees: action 0 = left, 1 = right.
A correct guess earns +1, a wrong one 0. Episodes last `episode_length` steps
and then truncate; they never terminate.

One frame shows where the square is, not where it is going, so a policy that
sees only the current frame scores about one half. The previous frame settles
it (`decode_heading`), which is exactly the information LFA's predictor input
zhat_t = P(mu_{t-1}, a_{t-1}) carries. Expected returns for the defaults
(episode_length 32, speed 5, square 12, image 96, so the track has L = 84 free
columns):

  random policy              episode_length / 2                 = 16.0
  best single-frame policy   episode_length * (1/2 + 1/(2 L))   ~ 16.19
  previous-frame policy      episode_length - 1/2               = 31.5
                             (the first guess of an episode is a coin flip)

Dynamics. The left column x of the square lives on [0, L], L = W - square.
Unfold the bouncing into a point u on a circle of 2L positions that advances
by `speed` each step; x = u for u <= L and x = 2L - u beyond, and the square
heads right while u < L. Rotation is a bijection and u starts uniform, so u is
uniform at every step: heading is independent of x except at the two walls
(x = 0 always heads right, x = L always left), which is the 1/(2L) above.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lfa_jax.envs.seeding import FirstResetSeed

LEFT, RIGHT = 0, 1


def random_return(episode_length: int = 32) -> float:
  """Expected return of a uniformly random policy (any speed or size)."""
  return episode_length / 2


def single_frame_return(episode_length: int = 32, image_size: int = 96,
                        square_size: int = 12) -> float:
  """Expected return of the best policy that sees only the current frame."""
  track = image_size - square_size
  return episode_length * (0.5 + 0.5 / track)


def optimal_return(episode_length: int = 32) -> float:
  """Expected return of the best policy that also sees the previous frame.

  Every guess but the first is certain; the first frame of an episode has no
  predecessor, so that guess is right half the time.
  """
  return episode_length - 0.5


def square_position(obs: np.ndarray) -> int:
  """Left column of the square in a frame.

  Args:
    obs: [H, W, 1] or [H, W] uint8 frame with one bright square.
  Returns:
    the smallest column index holding a lit pixel.
  """
  lit = np.flatnonzero(obs.reshape(obs.shape[0], obs.shape[1]).max(axis=0))
  if lit.size == 0:
    raise ValueError("no square in this frame")
  return int(lit[0])


def _column(u: int, track: int) -> int:
  """Left column of the square for unfolded position u in [0, 2 track)."""
  return u if u <= track else 2 * track - u


def decode_heading(prev_obs: np.ndarray, obs: np.ndarray, speed: int = 5,
                   square_size: int = 12) -> int:
  """The square's heading in `obs`, read from two consecutive frames.

  Args:
    prev_obs: [H, W, 1] uint8 frame t-1.
    obs: [H, W, 1] uint8 frame t.
    speed: pixels per step the environment was built with.
    square_size: side of the square the environment was built with.
  Returns:
    LEFT (0) or RIGHT (1); the correct action at frame t.
  """
  track = obs.shape[1] - square_size
  x_prev, x_now = square_position(prev_obs), square_position(obs)
  for u_prev in {x_prev, (2 * track - x_prev) % (2 * track)}:
    u_now = (u_prev + speed) % (2 * track)
    if _column(u_now, track) == x_now:
      return RIGHT if u_now < track else LEFT
  raise ValueError(f"frames are not consecutive: square at {x_prev} then {x_now}")


class MovingSquareEnv(gym.Env):
  """Guess the heading of a bouncing square; see the module docstring.

  Observation: Box(0, 255, [image_size, image_size, 1], uint8).
  Action: Discrete(2), 0 = heading left, 1 = heading right.
  Reward: 1.0 for a correct guess, else 0.0.
  """

  metadata = {"render_modes": []}

  def __init__(self, seed: int | None = None, episode_length: int = 32,
               speed: int = 5, square_size: int = 12, image_size: int = 96):
    """Builds the environment; `seed` seeds the first reset() if that reset passes no seed."""
    track = image_size - square_size
    if episode_length < 1:
      raise ValueError(f"episode_length must be >= 1, got {episode_length}")
    if square_size < 1 or track < 2:
      raise ValueError(f"square_size {square_size} does not fit in image_size {image_size}")
    if not 0 < speed < track:
      raise ValueError(f"speed must be in [1, {track - 1}], got {speed}")
    self.episode_length = episode_length
    self.speed = speed
    self.square_size = square_size
    self.image_size = image_size
    self._track = track
    self._row = (image_size - square_size) // 2
    self._first_seed = FirstResetSeed(seed)
    self._u = 0
    self._t = 0
    self.observation_space = gym.spaces.Box(0, 255, (image_size, image_size, 1), np.uint8)
    self.action_space = gym.spaces.Discrete(2)

  def _obs(self) -> np.ndarray:
    """[H, W, 1] uint8 frame of the current state."""
    frame = np.zeros((self.image_size, self.image_size, 1), np.uint8)
    x = _column(self._u, self._track)
    frame[self._row:self._row + self.square_size, x:x + self.square_size] = 255
    return frame

  def heading(self) -> int:
    """The correct action for the current frame (for tests and debugging)."""
    return RIGHT if self._u < self._track else LEFT

  def reset(self, *, seed: int | None = None,
            options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
    super().reset(seed=self._first_seed.take(seed))
    self._u = int(self.np_random.integers(2 * self._track))
    self._t = 0
    return self._obs(), {}

  def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
    if not self.action_space.contains(action):
      raise ValueError(f"action must be 0 or 1, got {action!r}")
    reward = float(int(action) == self.heading())
    self._u = (self._u + self.speed) % (2 * self._track)
    self._t += 1
    truncated = self._t >= self.episode_length
    return self._obs(), reward, False, truncated, {}
