"""Tests for lfa_jax.envs: spaces, check_env, seeding, preprocessing, errors."""

import os
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lfa_jax import envs
from lfa_jax.envs import doom

DOOM = ("takecover", "defendline")
OBS_SHAPES = {"carracing": (96, 96, 3), "takecover": (96, 96, 1),
              "defendline": (96, 96, 1), "toy": (96, 96, 1)}


class _CountingPixels(gym.Env):
  """[48, 64, 3] frames showing the step count; reward 1 a step; ends at step 5."""

  metadata = {"render_modes": []}
  observation_space = gym.spaces.Box(0, 255, (48, 64, 3), np.uint8)
  action_space = gym.spaces.Discrete(2)

  def reset(self, *, seed=None, options=None):
    super().reset(seed=seed)
    self.t = 0
    return self._obs(), {}

  def _obs(self):
    return np.full((48, 64, 3), self.t, np.uint8)

  def step(self, action):
    self.t += 1
    return self._obs(), 1.0, self.t >= 5, False, {}


_TEST_ID = "LfaTestCountingPixels-v0"
if _TEST_ID not in gym.registry:
  gym.register(_TEST_ID, entry_point=_CountingPixels)


def _check(env):
  with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
    check_env(env, skip_render_check=True)


def _frames(name, seed, steps=100, **options):
  """[steps, 96, 96, C] observations under a fixed action sequence, resetting at ends."""
  env = envs.make_env(name, seed, **options)
  discrete = isinstance(env.action_space, gym.spaces.Discrete)
  obs, _ = env.reset()
  out = [obs]
  for t in range(steps - 1):
    action = t % env.action_space.n if discrete else np.array([np.sin(t), 0.5, 0.0], np.float32)
    obs, _, terminated, truncated, _ = env.step(action)
    out.append(obs)
    if terminated or truncated:
      obs, _ = env.reset()
  env.close()
  return np.stack(out)


# ----------------------------------------------------------------- spaces


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_spaces_and_observations(name):
  env = envs.make_env(name, 0)
  shape = OBS_SHAPES[name]
  assert env.observation_space == gym.spaces.Box(0, 255, shape, np.uint8)
  obs, info = env.reset()
  assert obs.shape == shape and obs.dtype == np.uint8 and isinstance(info, dict)
  obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
  assert obs.shape == shape and obs.dtype == np.uint8
  assert isinstance(reward, float) and terminated is False and truncated is False
  info_ = envs.env_info(name)
  assert info_.obs_shape == shape
  if info_.discrete:
    assert env.action_space == gym.spaces.Discrete(info_.action_dim)
  else:
    assert env.action_space.shape == (info_.action_dim,)
  env.close()


def test_carracing_actions_are_continuous_steer_gas_brake():
  env = envs.make_env("carracing", 0)
  assert env.action_space == gym.spaces.Box(
      np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32), (3,), np.float32)
  env.close()


@pytest.mark.parametrize("name,buttons", [
    ("takecover", ("MOVE_LEFT", "MOVE_RIGHT")),
    ("defendline", ("TURN_LEFT", "TURN_RIGHT", "ATTACK"))])
def test_doom_action_sets_and_noop(name, buttons):
  env = envs.make_env(name, 0)
  assert env.action_space.n == len(buttons) and env.button_names == buttons
  env.close()
  env = envs.make_env(name, 0, noop=True)
  assert env.action_space.n == len(buttons) + 1
  assert env.button_names == ("NOOP",) + buttons
  assert env._actions[0] == [0.0] * len(buttons)
  assert envs.env_info(name, noop=True).action_dim == len(buttons) + 1
  env.close()


def test_doom_info_carries_game_variables():
  env = envs.make_env("defendline", 0)
  _, info = env.reset()
  assert info["health"] == 100.0 and "ammo2" in info
  env.close()


# -------------------------------------------------------------- check_env


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_check_env(name):
  env = envs.make_env(name, 0)
  _check(env)
  env.close()


def test_check_env_frame_skip():
  env = envs.make_env("carracing", 0, frame_skip=2)
  _check(env)
  env.close()


# ---------------------------------------------------------------- seeding


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_same_seed_same_first_100_observations(name):
  a = _frames(name, 7)
  assert a.shape == (100,) + OBS_SHAPES[name]
  assert np.array_equal(a, _frames(name, 7))
  if name != "carracing":  # CarRacing's seed changes the track, tested below
    assert not np.array_equal(a, _frames(name, 8))


def test_carracing_seed_changes_the_track():
  assert not np.array_equal(_frames("carracing", 7, steps=1), _frames("carracing", 8, steps=1))


def test_doom_reset_seed_reseeds():
  env = envs.make_env("takecover", 0)
  first = [env.reset(seed=5)[0]] + [env.step(t % 2)[0] for t in range(30)]
  again = [env.reset(seed=5)[0]] + [env.step(t % 2)[0] for t in range(30)]
  assert np.array_equal(np.stack(first), np.stack(again))
  env.close()


class _NoisePixels(gym.Env):
  """[48, 64, 3] frames drawn from the env's np_random, so a frame shows which stream the env is on."""

  metadata = {"render_modes": []}
  observation_space = gym.spaces.Box(0, 255, (48, 64, 3), np.uint8)
  action_space = gym.spaces.Discrete(2)

  def reset(self, *, seed=None, options=None):
    super().reset(seed=seed)
    return self._obs(), {}

  def _obs(self):
    return self.np_random.integers(0, 256, (48, 64, 3), dtype=np.uint8)

  def step(self, action):
    return self._obs(), 0.0, False, False, {}


def _unseeded_episodes(env, episodes=2, steps=60):
  """The frames of `episodes` episodes each begun by an unseeded reset (a fixed action sequence)."""
  out = []
  for _ in range(episodes):
    out.append(env.reset()[0])
    for t in range(steps):
      obs, _, terminated, truncated, _ = env.step(t % 2)
      out.append(obs)
      if terminated or truncated:
        break
  return np.stack(out)


def _check_seeded_reset_uses_up_the_constructor_seed(make):
  """`make(seed)` builds an env whose first unseeded reset uses `seed`. After reset(seed=5), the
  unseeded resets continue 5's stream: the same whatever the env was built with, and not the
  constructor's game again."""
  def after_seeded_reset(built_with):
    env = make(built_with)
    try:
      env.reset(seed=5)
      return _unseeded_episodes(env)
    finally:
      env.close()
  env = make(0)
  try:
    constructors_own = _unseeded_episodes(env)
  finally:
    env.close()
  a, b = after_seeded_reset(0), after_seeded_reset(1)
  assert a.shape == b.shape and np.array_equal(a, b)
  assert a.shape != constructors_own.shape or not np.array_equal(a, constructors_own)


@pytest.mark.parametrize("name", DOOM)
def test_doom_seeded_reset_uses_up_the_constructor_seed(name):
  pytest.importorskip("vizdoom")
  _check_seeded_reset_uses_up_the_constructor_seed(lambda seed: envs.make_env(name, seed))


def test_pixel_wrapper_seeded_reset_uses_up_the_constructor_seed():
  _check_seeded_reset_uses_up_the_constructor_seed(
      lambda seed: envs.PixelWrapper(_NoisePixels(), seed=seed, image_size=16))


def test_make_env_seeds_the_action_space():
  a = envs.make_env("toy", 3).action_space
  b = envs.make_env("toy", 3).action_space
  assert [a.sample() for _ in range(20)] == [b.sample() for _ in range(20)]


# ---------------------------------------------------------- preprocessing


def _raw_doom(screen_format):
  """A bare take_cover DoomGame at 160x120 in the given format, seeded 3."""
  vzd = pytest.importorskip("vizdoom")
  game = vzd.DoomGame()
  game.load_config(os.path.join(vzd.scenarios_path, "take_cover.cfg"))
  game.set_doom_config_path(doom.DOOM_INI)
  game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
  game.set_screen_format(screen_format)
  game.set_window_visible(False)
  game.set_sound_enabled(False)
  game.set_seed(3)
  game.init()
  game.new_episode()
  return game


def test_rgb_to_gray_is_bt601_luma():
  rgb = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
  exact = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
  gray = envs.rgb_to_gray(rgb)
  assert gray.shape == (120, 160) and gray.dtype == np.uint8
  assert np.abs(gray - exact).max() <= 0.51  # OpenCV rounds in 14-bit fixed point


def test_gray8_is_not_bt601_luma_so_rgb24_is_used():
  """vizdoom's GRAY8 maps colours with other weights (red counts less).

  If this ever fails, GRAY8 has become Y = 0.299 R + 0.587 G + 0.114 B to
  within rounding and DoomEnv could request it instead of converting RGB24.
  """
  vzd = pytest.importorskip("vizdoom")
  gray_game, rgb_game = _raw_doom(vzd.ScreenFormat.GRAY8), _raw_doom(vzd.ScreenFormat.RGB24)
  worst = 0.0
  for t in range(20):
    gray8 = gray_game.get_state().screen_buffer
    rgb = rgb_game.get_state().screen_buffer
    assert gray8.shape == (120, 160) and rgb.shape == (120, 160, 3)
    exact = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    assert np.abs(envs.rgb_to_gray(rgb) - exact).max() <= 0.51  # OpenCV rounds in 14-bit fixed point
    worst = max(worst, float(np.abs(gray8 - exact).max()))
    action = [float(t % 2), float(1 - t % 2)]
    assert gray_game.make_action(action, 4) == rgb_game.make_action(action, 4)
  gray_game.close()
  rgb_game.close()
  assert worst > 1.5, "GRAY8 now matches BT.601 luma: switch DoomEnv to GRAY8"


def test_doom_observation_is_resized_luma_of_the_screen():
  vzd = pytest.importorskip("vizdoom")
  game = _raw_doom(vzd.ScreenFormat.RGB24)
  expected = envs.resize_frame(envs.rgb_to_gray(game.get_state().screen_buffer), 96)
  game.close()
  env = envs.DoomEnv("take_cover.cfg", ("MOVE_LEFT", "MOVE_RIGHT"))
  env.game.set_seed(3)
  env.game.new_episode()
  assert np.array_equal(env._observe(), expected)
  env.close()


def test_resize_frame():
  frame = np.zeros((120, 160), np.uint8)
  frame[:, 80:] = 200
  out = envs.resize_frame(frame, 96)
  assert out.shape == (96, 96, 1) and out.dtype == np.uint8
  assert out[0, 0, 0] == 0 and out[0, -1, 0] == 200
  same = np.ones((96, 96, 3), np.uint8)
  assert envs.resize_frame(same, 96) is not same


# ------------------------------------------------------------- frame skip


@pytest.mark.parametrize("frame_skip", [1, 4])
def test_takecover_reward_per_step_is_frame_skip_while_alive(frame_skip):
  env = envs.make_env("takecover", 0, frame_skip=frame_skip)
  env.reset()
  ret, steps = 0.0, 0
  while True:
    tic = env.game.get_episode_time()
    _, reward, terminated, truncated, _ = env.step(steps % 2)
    ret, steps = ret + reward, steps + 1
    if terminated or truncated:
      break
    assert reward == frame_skip and env.game.get_episode_time() - tic == frame_skip
  assert terminated and not truncated
  assert ret == env.game.get_episode_time() - 1  # +1 a tic survived; starts at tic 1
  env.close()


@pytest.mark.parametrize("name,options,expected", [
    ("takecover", {"frame_skip": 0}, 4), ("defendline", {}, 4),
    ("carracing", {"frame_skip": 0}, 1), ("carracing", {"frame_skip": 3}, 3)])
def test_frame_skip_zero_means_default(name, options, expected):
  env = envs.make_env(name, 0, **options)
  assert env.frame_skip == expected == envs.env_info(name, **options).frame_skip
  env.close()


def test_doom_timeout_truncates():
  env = envs.make_env("takecover", 0, episode_timeout=20)
  env.reset()
  for _ in range(10):
    _, _, terminated, truncated, info = env.step(0)
    if terminated or truncated:
      break
  assert truncated and not terminated and info["health"] > 0
  env.close()


def test_gym_id_is_resized_and_frame_skipped():
  env = envs.make_env(_TEST_ID, 0, frame_skip=3)
  assert env.observation_space == gym.spaces.Box(0, 255, (96, 96, 3), np.uint8)
  obs, _ = env.reset()
  assert obs.shape == (96, 96, 3) and obs.max() == 0
  obs, reward, terminated, _, _ = env.step(0)
  assert reward == 3.0 and not terminated and obs.min() == 3
  obs, reward, terminated, _, _ = env.step(0)
  assert reward == 2.0 and terminated and obs.min() == 5
  assert envs.env_info(_TEST_ID) == envs.EnvInfo((96, 96, 3), True, 2, 1)
  _check(envs.make_env(_TEST_ID, 0, frame_skip=2))


def test_image_size_option():
  env = envs.make_env("takecover", 0, image_size=64)
  assert env.reset()[0].shape == (64, 64, 1)
  env.close()
  assert envs.make_env("toy", 0, image_size=64).reset()[0].shape == (64, 64, 1)


# ----------------------------------------------------------------- errors


def test_unknown_name():
  with pytest.raises(ValueError, match=r"carracing, takecover, defendline, toy.*gymnasium id"):
    envs.make_env("doom", 0)


def test_non_image_gym_id():
  with pytest.raises(ValueError, match="not a uint8 image"):
    envs.make_env("CartPole-v1", 0)


def test_unknown_option():
  with pytest.raises(TypeError, match=r"frameskip.*valid options: episode_timeout, frame_skip"):
    envs.make_env("takecover", 0, frameskip=4)
  with pytest.raises(TypeError, match=r"speed.*valid options: frame_skip, image_size, noop$"):
    envs.make_env("carracing", 0, speed=3)


def test_bad_option_values():
  with pytest.raises(ValueError, match="frame_skip"):
    envs.make_env("toy", 0, frame_skip=-1)
  with pytest.raises(ValueError, match="noop=True is only for ViZDoom"):
    envs.make_env("carracing", 0, noop=True)
  with pytest.raises(ValueError, match="toy has no frame skip"):
    envs.make_env("toy", 0, frame_skip=4)


def test_missing_vizdoom(monkeypatch):
  monkeypatch.setitem(sys.modules, "vizdoom", None)
  with pytest.raises(ImportError, match=r"pip install 'lfa-jax\[vizdoom\]' or pip install vizdoom"):
    envs.make_env("takecover", 0)


def test_missing_box2d(monkeypatch):
  monkeypatch.setitem(sys.modules, "Box2D", None)
  with pytest.raises(ImportError, match=r"pip install 'gymnasium\[box2d\]'"):
    envs.make_env("carracing", 0)


# ------------------------------------------------------------- episode ends


class _ScriptedDoomGame:
  """A stand-in DoomGame: the screen's value is the episode tic; the engine's own timeout and a death at
  `death_tic` end the episode as ViZDoom does, after which get_state() is None."""

  death_tic = None

  def __init__(self):
    self.timeout, self.time, self.finished = 0, 0, True

  def load_config(self, path):
    self.timeout = 0

  def get_available_buttons(self):
    return [type("B", (), {"name": "MOVE_LEFT"}), type("B", (), {"name": "MOVE_RIGHT"})]

  def get_available_game_variables(self):
    return []

  def __getattr__(self, name):  # the setters __init__ calls
    if name.startswith("set_") or name == "init" or name == "close":
      return lambda *a: None
    raise AttributeError(name)

  def set_episode_timeout(self, tics):
    self.timeout = tics

  def get_episode_timeout(self):
    return self.timeout

  def new_episode(self):
    self.time, self.finished = 0, False

  def get_episode_time(self):
    return self.time

  def is_episode_finished(self):
    return self.finished

  def is_player_dead(self):
    return self.death_tic is not None and self.time >= self.death_tic

  def is_episode_timeout_reached(self):
    return bool(self.timeout) and self.time >= self.timeout

  def make_action(self, action, tics):
    for _ in range(tics):
      self.time += 1
      if self.is_player_dead() or self.is_episode_timeout_reached():
        self.finished = True
        break
    return 1.0

  def get_state(self):
    if self.finished:
      return None
    return type("S", (), {"screen_buffer": np.full((120, 160, 3), self.time, np.uint8)})


def _scripted_doom(monkeypatch, death_tic=None, **kwargs):
  game = type("Game", (_ScriptedDoomGame,), {"death_tic": death_tic})
  fake = type("vizdoom", (), {"DoomGame": game, "scenarios_path": "/nowhere",
                              "ScreenResolution": type("R", (), {"RES_160X120": 0}),
                              "ScreenFormat": type("F", (), {"RGB24": 0}), "Mode": type("M", (), {"PLAYER": 0})})
  monkeypatch.setattr(doom, "import_vizdoom", lambda: fake)
  return envs.DoomEnv("scripted.cfg", ("MOVE_LEFT", "MOVE_RIGHT"), image_size=8, **kwargs)


def test_doom_timeout_ends_with_the_true_final_frame(monkeypatch):
  env = _scripted_doom(monkeypatch, frame_skip=4, episode_timeout=10)
  obs, _ = env.reset(seed=0)
  assert obs[0, 0, 0] == 0
  frames, ends = [], []
  while True:
    obs, reward, terminated, truncated, _ = env.step(0)
    frames.append(int(obs[0, 0, 0]))
    ends.append((terminated, truncated))
    if terminated or truncated:
      break
  assert frames == [4, 8, 10]  # the last step holds the action for the 2 tics left; its frame is tic 10's
  assert ends[-1] == (False, True) and not any(any(e) for e in ends[:-1])
  with pytest.raises(RuntimeError, match="after the episode ended"):
    env.step(0)
  env.reset()
  assert env.step(1)[0][0, 0, 0] == 4  # a new episode


def test_doom_death_is_a_termination_even_at_the_timeout_tic(monkeypatch):
  env = _scripted_doom(monkeypatch, death_tic=10, frame_skip=4, episode_timeout=10)
  env.reset(seed=0)
  results = [env.step(0) for _ in range(3)]
  assert [r[2:4] for r in results] == [(False, False), (False, False), (True, False)]
  assert results[-1][0][0, 0, 0] == 8  # the frame after death is not observable: the last one is repeated


def test_doom_timeout_matches_the_engines_episode_length():
  """The wrapper's own timeout ends the episode at the tic ViZDoom's would; its final frame is a new one."""
  vzd = pytest.importorskip("vizdoom")
  game = vzd.DoomGame()
  game.load_config(os.path.join(vzd.scenarios_path, "take_cover.cfg"))
  game.set_doom_config_path(doom.DOOM_INI)  # not ./_vizdoom.ini
  game.set_window_visible(False)
  game.set_sound_enabled(False)
  game.set_episode_timeout(50)
  game.init()
  game.set_seed(3)
  game.new_episode()
  engine_steps = 0
  while not game.is_episode_finished():
    game.make_action([1.0, 0.0], 4)
    engine_steps += 1
  assert game.is_episode_timeout_reached()
  game.close()
  env = envs.DoomEnv("take_cover.cfg", ("MOVE_LEFT", "MOVE_RIGHT"), frame_skip=4, episode_timeout=50)
  prev, _ = env.reset(seed=3)
  steps = 0
  while True:
    obs, _, terminated, truncated, _ = env.step(0)
    steps += 1
    if terminated or truncated:
      break
    prev = obs
  env.close()
  assert (terminated, truncated) == (False, True) and steps == engine_steps == 13
  assert not np.array_equal(obs, prev)
