"""The sac_stack baseline on carracing.py's experiment (SPEC; lfa_jax/baselines/sac_stack.py).

SAC on 4 stacked frames with LFA's encoder CNN: replay of train.replay_capacity = 100,000
transitions (single uint8 frames), twin critics with Polyak targets, automatic entropy tuning;
tanh-squashed Gaussian actions.
Env, seeds, evaluation, reward scale and step budget are carracing.py's; `config.baseline_config`
sets the algo, the 4-frame stack, and no Stage 1.
"""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  return baseline_config(load_config_file("carracing"), "sac_stack")
