"""The ppo_stack baseline on takecover_cpu.py's experiment: LFA's 2-core CPU budget, so the two compare at the
same step budget and arithmetic (200k steps, bfloat16 compute — see `lfa_jax.config.apply_cpu_budget`).
"""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  return baseline_config(load_config_file("takecover_cpu"), "ppo_stack")
