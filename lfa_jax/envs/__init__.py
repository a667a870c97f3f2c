"""Environments for LFA (`make`: `make_env`, a run config's `make_env_fn`; `doom`, `pixels`, `toy`; `frames`, `seeding`)."""

from lfa_jax.envs.doom import DoomEnv  # noqa: F401
from lfa_jax.envs.frames import IMAGE_SIZE, resize_frame, rgb_to_gray  # noqa: F401
from lfa_jax.envs.make import (ENV_NAMES, EnvInfo, action_space_of, env_info, env_options, make_env,  # noqa: F401
                               make_env_fn)
from lfa_jax.envs.pixels import PixelWrapper  # noqa: F401
