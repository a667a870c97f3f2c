"""The ppo_stack baseline on takecover.py's experiment (SPEC; lfa_jax/baselines/ppo_stack.py).

PPO on 4 stacked frames: LFA's encoder CNN with the stack as input channels, trained end to end
by the PPO loss (SPEC's PPO hyperparameters), no VAE.
Env, seeds, evaluation, reward scale and step budget are takecover.py's; `config.baseline_config`
sets the algo, the 4-frame stack, and no Stage 1.
"""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  return baseline_config(load_config_file("takecover"), "ppo_stack")
