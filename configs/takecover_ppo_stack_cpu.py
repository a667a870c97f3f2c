"""takecover_ppo_stack within a 2-core CPU budget: the same step budget as takecover_cpu.py, nothing else changed.

* train.total_steps 1M -> 200k: LFA's CPU budget (lfa_jax.config.apply_cpu_budget), so the two compare
  at the same number of environment steps. The PPO hyperparameters stay SPEC's; PPO through the CNN
  on every minibatch makes this run slower per step than LFA's on CPU (bin/bench_table6.py measures it).
"""

from lfa_jax.config import load_config_file


def get_config():
  c = load_config_file("takecover_ppo_stack")
  c.train.total_steps = 200_000
  return c
