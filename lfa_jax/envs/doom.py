"""ViZDoom scenarios as lean gymnasium envs (`DoomEnv`): Take Cover and Defend the Line, grayscale frames.

ViZDoom renders 160x120 RGB24, converted to luma Y = 0.299 R + 0.587 G + 0.114 B
(OpenCV's RGB2GRAY, exact to rounding) and resized with INTER_AREA. vizdoom's
own GRAY8 format is not that Y (it weighs red far less; frames differ by up to
~20 levels, see tests/envs/test_envs.py), so it is not used.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import gymnasium as gym
import numpy as np

from lfa_jax.envs.frames import IMAGE_SIZE, resize_frame, rgb_to_gray
from lfa_jax.envs.seeding import FirstResetSeed

# scenario cfg and the buttons the paper uses, in the cfg's order.
DOOM_SCENARIOS = {
    "takecover": ("take_cover.cfg", ("MOVE_LEFT", "MOVE_RIGHT")),
    "defendline": ("defend_the_line.cfg", ("TURN_LEFT", "TURN_RIGHT", "ATTACK")),
}
# ZDoom writes an engine ini on start; keep it out of the working directory.
DOOM_INI = os.path.join(tempfile.gettempdir(), "lfa_jax_vizdoom.ini")


def import_vizdoom():
  try:
    import vizdoom  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ImportError(
        "ViZDoom environments need the vizdoom package: "
        "pip install 'lfa-jax[vizdoom]' or pip install vizdoom") from e
  return vizdoom


class DoomEnv(gym.Env):
  """A vizdoom scenario as a lean gymnasium.Env, driving DoomGame directly.

  Observation: Box(0, 255, [S, S, 1], uint8), grayscale Y of the 160x120 frame.
  Action: Discrete(n), one button pressed per action (index 0 = no-op when
    `noop`); each agent step holds it for `frame_skip` tics.
  Reward: the scenario's own, summed over the tics.
  terminated when the player dies (or the map ends), truncated on the
  episode timeout. info: the cfg's game variables, e.g. {"health": 100.0}.
  After the episode ends the last frame is repeated.

  The timeout (the cfg's, or `episode_timeout`) is counted here, not by the
  engine: once the engine ends an episode `get_state()` is None, so the frame at
  a timeout would be lost. The step that reaches the timeout holds the action
  only for the tics left, and its observation is the true frame at the
  timeout, which the truncation bootstrap needs.
  """

  metadata = {"render_modes": []}

  def __init__(self, cfg: str, buttons: tuple[str, ...], seed: int | None = None,
               frame_skip: int = 4, noop: bool = False,
               image_size: int = IMAGE_SIZE, episode_timeout: int | None = None):
    """Starts the game.

    Args:
      cfg: scenario config file name inside `vizdoom.scenarios_path`.
      buttons: the button names the cfg must list, in order.
      seed: seeds the first reset() if that reset passes no seed.
      frame_skip: tics per agent step (>= 1).
      noop: add the all-off action at index 0.
      image_size: side S of the observation.
      episode_timeout: tics per episode; None keeps the cfg's.
    """
    vzd = import_vizdoom()
    self.frame_skip = frame_skip
    self.image_size = image_size
    self._first_seed = FirstResetSeed(seed)
    game = vzd.DoomGame()
    game.load_config(os.path.join(vzd.scenarios_path, cfg))
    got = tuple(b.name for b in game.get_available_buttons())
    if got != buttons:
      raise RuntimeError(f"{cfg} lists buttons {got}, expected {buttons}")
    game.set_doom_config_path(DOOM_INI)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.set_window_visible(False)
    game.set_sound_enabled(False)
    game.set_audio_buffer_enabled(False)
    game.set_mode(vzd.Mode.PLAYER)
    self.episode_timeout = int(game.get_episode_timeout() if episode_timeout is None else episode_timeout)
    game.set_episode_timeout(0)  # counted by step() (class docstring); 0 means none
    game.init()
    self.game = game
    self._variables = tuple(game.get_available_game_variables())
    self._variable_names = tuple(v.name.lower() for v in self._variables)
    n = len(buttons)
    actions = [[float(i == j) for j in range(n)] for i in range(n)]
    self._actions = ([[0.0] * n] if noop else []) + actions
    self.button_names = (("NOOP",) if noop else ()) + buttons
    self.observation_space = gym.spaces.Box(0, 255, (image_size, image_size, 1), np.uint8)
    self.action_space = gym.spaces.Discrete(len(self._actions))
    self._last_obs = np.zeros(self.observation_space.shape, np.uint8)
    self._ended = True  # until the first reset

  def _observe(self) -> np.ndarray:
    """[S, S, 1] uint8 frame of the current state (last frame once finished)."""
    state = self.game.get_state()
    if state is not None:
      self._last_obs = resize_frame(rgb_to_gray(state.screen_buffer), self.image_size)
    return self._last_obs.copy()

  def _info(self) -> dict[str, float]:
    return {name: self.game.get_game_variable(v)
            for name, v in zip(self._variable_names, self._variables)}

  def reset(self, *, seed: int | None = None,
            options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
    super().reset(seed=self._first_seed.take(seed))
    self.game.set_seed(int(self.np_random.integers(2**31 - 1)))
    self.game.new_episode()
    self._ended = False
    return self._observe(), self._info()

  def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
    if not self.action_space.contains(action):
      raise ValueError(f"action must be in [0, {self.action_space.n}), got {action!r}")
    if self._ended or self.game.is_episode_finished():
      raise RuntimeError("step() after the episode ended; call reset()")
    tics = self.frame_skip
    if self.episode_timeout:
      tics = max(1, min(tics, self.episode_timeout - self.game.get_episode_time()))
    reward = float(self.game.make_action(self._actions[int(action)], tics))
    terminated = self.game.is_episode_finished()  # the player died or the map ended
    truncated = (not terminated and self.episode_timeout > 0
                 and self.game.get_episode_time() >= self.episode_timeout)
    self._ended = terminated or truncated
    return self._observe(), reward, terminated, truncated, self._info()

  def close(self):
    self.game.close()
