"""ppo_stack on the toy env with the smoke config's small networks: for tests and demos (a minute or two on CPU)."""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  c = baseline_config(load_config_file("smoke"), "ppo_stack")
  c.train.total_steps = 16_384
  return c
