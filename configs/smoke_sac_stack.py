"""sac_stack on the toy env with the smoke config's small networks: for tests and demos."""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  c = baseline_config(load_config_file("smoke"), "sac_stack")
  c.train.total_steps = 4_096
  c.train.rollout_len = 32
  c.sac.batch = 64
  c.sac.learning_starts = 512
  # One update per 4 transitions (2 per vector step of 8 envs) keeps a CPU run to minutes.
  c.sac.update_every = 4
  c.eval.every = 2_048
  c.log.checkpoint_every = 2_048
  return c
