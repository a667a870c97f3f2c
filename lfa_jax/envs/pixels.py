"""Any gymnasium env with an image observation as an lfa_jax env (`PixelWrapper`: frame skip, resize, seeding)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lfa_jax.envs.frames import IMAGE_SIZE, resize_frame
from lfa_jax.envs.seeding import FirstResetSeed


def require_box2d():
  try:
    import Box2D  # pylint: disable=import-outside-toplevel,unused-import
  except ImportError as e:
    raise ImportError(
        "CarRacing needs Box2D: pip install 'gymnasium[box2d]'") from e


class PixelWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
  """Frame skip, resize to [S, S, C] uint8 and first-reset seeding.

  Wraps a gymnasium env whose observation is an [H, W] or [H, W, C] uint8
  image (C = 1 or 3).
  """

  def __init__(self, env: gym.Env, seed: int | None = None, frame_skip: int = 1,
               image_size: int = IMAGE_SIZE):
    gym.utils.RecordConstructorArgs.__init__(
        self, seed=seed, frame_skip=frame_skip, image_size=image_size)
    super().__init__(env)
    space = env.observation_space
    if not is_image_space(space):
      raise ValueError(
          f"{env.spec.id if env.spec else env} has observation space {space}, not a "
          "uint8 image [H, W] or [H, W, 1|3]; lfa_jax only runs pixel environments")
    channels = 1 if len(space.shape) == 2 else space.shape[2]
    self.frame_skip = frame_skip
    self.image_size = image_size
    self._first_seed = FirstResetSeed(seed)
    self.observation_space = gym.spaces.Box(0, 255, (image_size, image_size, channels), np.uint8)

  def reset(self, *, seed: int | None = None,
            options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
    obs, info = self.env.reset(seed=self._first_seed.take(seed), options=options)
    return resize_frame(obs, self.image_size), info

  def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
    total = 0.0
    for _ in range(self.frame_skip):
      obs, reward, terminated, truncated, info = self.env.step(action)
      total += float(reward)
      if terminated or truncated:
        break
    return resize_frame(obs, self.image_size), total, terminated, truncated, info


def is_image_space(space: gym.Space) -> bool:
  return (isinstance(space, gym.spaces.Box) and space.dtype == np.uint8
          and (len(space.shape) == 2 or (len(space.shape) == 3 and space.shape[2] in (1, 3))))
