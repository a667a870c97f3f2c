"""CarRacing-v3, paper-faithful (SPEC): continuous steer/gas/brake, RGB, frame skip 1, 1M steps."""

from lfa_jax.config import default_config


def get_config():
  c = default_config()
  c.env_name = "carracing"
  # Steer 0, gas 0.5, brake -1.0 before clipping to [0, 1]: at the initial std the car accelerates
  # (mean gas 0.50) and rarely brakes (brake > 0 on about 5% of steps, mean 0.013). README: CarRacing.
  c.net.init_action_mean = (0.0, 0.5, -1.0)
  return c
