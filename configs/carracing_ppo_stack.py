"""ppo_stack baseline on carracing: PPO on 4 stacked frames, LFA's encoder CNN trained end to end, no VAE (SPEC).

Everything else is carracing.py's (env options, reward scale, PPO hyperparameters, envs, seeds,
evaluation, budget): only the algorithm and the input change.
"""

from lfa_jax.config import load_config_file


def get_config():
  c = load_config_file("carracing")
  c.algo = "ppo_stack"
  c.env.frame_stack = 4
  # No Stage 1 in the baselines: every step of train.total_steps is an RL step (zeroed so config.json says so).
  c.train.pretrain_steps = 0
  c.train.pretrain_epochs = 0
  return c
