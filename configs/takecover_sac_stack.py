"""sac_stack baseline on takecover: SAC on 4 stacked frames with LFA's encoder CNN (SPEC; lfa_jax/baselines/sac_stack.py).

Replay of train.replay_capacity = 100,000 transitions (single uint8 frames), twin critics with
Polyak targets, automatic entropy tuning; envs, seeds, evaluation, reward scale and budget are
takecover.py's.
"""

from lfa_jax.config import load_config_file


def get_config():
  c = load_config_file("takecover")
  c.algo = "sac_stack"
  c.env.frame_stack = 4
  c.train.pretrain_steps = 0
  c.train.pretrain_epochs = 0
  return c
