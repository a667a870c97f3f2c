"""Environments for LFA: one `make_env(name, seed, **options)` for all of them, and a run config's env (`make_env_fn`).

Every environment returns uint8 observations of shape [S, S, C] (S =
`image_size`, 96 by default; C = 3 for RGB, 1 for grayscale) with
observation_space Box(0, 255, [S, S, C], uint8). The learner scales to [0, 1].

  name        environment                          obs          actions
  carracing   gymnasium CarRacing-v3, continuous   [96,96,3]    Box(3): steer, gas, brake
  takecover   vizdoom take_cover.cfg               [96,96,1]    Discrete(2): MOVE_LEFT, MOVE_RIGHT
  defendline  vizdoom defend_the_line.cfg          [96,96,1]    Discrete(3): TURN_LEFT, TURN_RIGHT, ATTACK
  toy         lfa_jax.envs.toy.MovingSquareEnv          [96,96,1]    Discrete(2): left, right
  any other registered gymnasium id with an image observation, resized to [96,96,C].

ViZDoom frames are the luma of its RGB render, resized (`lfa_jax.envs.doom`); other
environments are wrapped by `lfa_jax.envs.pixels.PixelWrapper`.

Options (all environments): frame_skip (0 = the environment's default: 4 for
ViZDoom, 1 otherwise; agent steps repeat the action and sum the rewards,
stopping at the end of an episode), noop (ViZDoom only: add an all-buttons-off
action at index 0), image_size. ViZDoom also takes episode_timeout (tics; None
keeps the cfg's, which for both scenarios is no timeout); toy takes
episode_length, speed and square_size.

Seeding: the first reset() without a seed uses make_env's `seed`; later resets
continue that stream, and reset(seed=s) reseeds: make_env's `seed` is then used
up, so the unseeded resets after it continue s's stream rather than replay the
game of make_env's `seed`. The action and observation
spaces are seeded with `seed` too. ViZDoom draws each episode's game seed from
the env's np_random, so a seed fixes every episode.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import gymnasium as gym
import numpy as np

from lfa_jax.envs import toy
from lfa_jax.envs.doom import DOOM_SCENARIOS, DoomEnv
from lfa_jax.envs.frames import IMAGE_SIZE
from lfa_jax.envs.pixels import PixelWrapper, require_box2d
from lfa_jax.errors import ConfigError

ENV_NAMES = ("carracing", "takecover", "defendline", "toy")

_COMMON_OPTIONS = {"frame_skip": 0, "noop": False, "image_size": IMAGE_SIZE}
_EXTRA_OPTIONS = {
    "carracing": {},
    "takecover": {"episode_timeout": None},
    "defendline": {"episode_timeout": None},
    "toy": {"episode_length": 32, "speed": 5, "square_size": 12},
}
_DEFAULT_FRAME_SKIP = {"takecover": 4, "defendline": 4}


@dataclasses.dataclass(frozen=True)
class EnvInfo:
  """What a network factory needs to know about an environment.

  Attributes:
    obs_shape: [S, S, C] of the uint8 observations.
    discrete: True for Discrete actions, False for a continuous Box.
    action_dim: number of discrete actions, or length of the action vector.
    frame_skip: simulator frames (ViZDoom tics) per agent step.
  """
  obs_shape: tuple[int, int, int]
  discrete: bool
  action_dim: int
  frame_skip: int


def _resolve_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
  """Checks option names and values; fills defaults (frame_skip 0 -> default)."""
  valid = {**_COMMON_OPTIONS, **_EXTRA_OPTIONS.get(name, {})}
  unknown = sorted(set(options) - set(valid))
  if unknown:
    raise TypeError(
        f"make_env({name!r}) got unknown option(s) {', '.join(unknown)}; "
        f"valid options: {', '.join(sorted(valid))}")
  resolved = {**valid, **options}
  frame_skip, image_size = resolved["frame_skip"], resolved["image_size"]
  if not isinstance(frame_skip, (int, np.integer)) or frame_skip < 0:
    raise ConfigError(f"frame_skip must be an int >= 0 (0 = default), got {frame_skip!r}")
  if not isinstance(image_size, (int, np.integer)) or image_size < 8:
    raise ConfigError(f"image_size must be an int >= 8, got {image_size!r}")
  resolved["frame_skip"] = int(frame_skip) or _DEFAULT_FRAME_SKIP.get(name, 1)
  resolved["image_size"] = int(image_size)
  if resolved["noop"] and name not in DOOM_SCENARIOS:
    raise ConfigError(f"noop=True is only for ViZDoom ({', '.join(DOOM_SCENARIOS)}), not {name!r}")
  if name == "toy" and resolved["frame_skip"] != 1:
    raise ConfigError(f"toy has no frame skip; frame_skip must be 0 or 1, got {frame_skip}")
  return resolved


def _check_name(name: str):
  if name not in ENV_NAMES and name not in gym.registry:
    raise ConfigError(
        f"unknown environment {name!r}: use one of {', '.join(ENV_NAMES)} "
        "or a registered gymnasium id (e.g. 'CarRacing-v3')")


def make_env(name: str, seed: int, **options) -> gym.Env:
  """Builds an environment with uint8 [S, S, C] observations.

  Args:
    name: one of ENV_NAMES or a registered gymnasium id with image observations.
    seed: seeds the first reset() and the action/observation spaces.
    **options: frame_skip, noop, image_size, and per environment
      episode_timeout (ViZDoom) or episode_length, speed, square_size (toy);
      see the module docstring.
  Returns:
    a gymnasium.Env. Raises ValueError for an unknown name or a bad value,
    TypeError for an unknown option, ImportError for a missing simulator.
  """
  _check_name(name)
  o = _resolve_options(name, options)
  if name in DOOM_SCENARIOS:
    cfg, buttons = DOOM_SCENARIOS[name]
    env = DoomEnv(cfg, buttons, seed=seed, frame_skip=o["frame_skip"], noop=o["noop"],
                  image_size=o["image_size"], episode_timeout=o["episode_timeout"])
  elif name == "toy":
    env = toy.MovingSquareEnv(seed=seed, episode_length=o["episode_length"],
                              speed=o["speed"], square_size=o["square_size"],
                              image_size=o["image_size"])
  else:
    if name == "carracing":
      require_box2d()
      inner = gym.make("CarRacing-v3", continuous=True)
    else:
      inner = gym.make(name)
    env = PixelWrapper(inner, seed=seed, frame_skip=o["frame_skip"], image_size=o["image_size"])
  env.action_space.seed(seed)
  env.observation_space.seed(seed)
  return env


def env_info(name: str, **options) -> EnvInfo:
  """Observation shape and action kind of `make_env(name, 0, **options)`.

  Cheap for ENV_NAMES (no simulator starts); a gymnasium id is built once.
  """
  _check_name(name)
  o = _resolve_options(name, options)
  size = o["image_size"]
  if name in DOOM_SCENARIOS:
    n = len(DOOM_SCENARIOS[name][1]) + int(o["noop"])
    return EnvInfo((size, size, 1), True, n, o["frame_skip"])
  if name == "toy":
    return EnvInfo((size, size, 1), True, 2, 1)
  if name == "carracing":
    return EnvInfo((size, size, 3), False, 3, o["frame_skip"])
  env = make_env(name, 0, **options)
  try:
    space = env.action_space
    discrete = isinstance(space, gym.spaces.Discrete)
    if not discrete and not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
      raise ValueError(f"{name} has action space {space}; expected Discrete or a 1-D Box")
    dim = int(space.n) if discrete else int(space.shape[0])
    return EnvInfo(tuple(env.observation_space.shape), discrete, dim, o["frame_skip"])
  finally:
    env.close()


# ----------------------------------------------------------------------------- from a run's config


def env_options(config) -> dict:
  """The `make_env` options of a run's config (its env.* fields)."""
  opts = {"frame_skip": int(config.env.frame_skip), "image_size": int(config.env.image_size)}
  if config.env.noop:
    opts["noop"] = True
  if config.env.episode_timeout:
    opts["episode_timeout"] = int(config.env.episode_timeout)
  return opts


def _make_configured(name: str, opts: dict, seed: int) -> gym.Env:
  return make_env(name, seed=seed, **opts)


def make_env_fn(config):
  """`env_fn(seed) -> env` of a run's config (picklable, for env worker processes)."""
  return functools.partial(_make_configured, config.env_name, env_options(config))


def action_space_of(config) -> gym.Space:
  """The action space of a run's env (builds one env and closes it)."""
  env = make_env_fn(config)(0)
  try:
    return env.action_space
  finally:
    env.close()
