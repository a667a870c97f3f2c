"""ppo_stack on the toy env with the smoke config's small networks: for tests and demos (a minute or two on CPU)."""

from lfa_jax.config import load_config_file


def get_config():
  c = load_config_file("smoke")
  c.algo = "ppo_stack"
  c.env.frame_stack = 4
  c.train.total_steps = 16_384
  c.train.pretrain_steps = 0  # no Stage 1 in the baselines; set so the saved config says so
  c.train.pretrain_epochs = 0
  return c
