"""The sac_stack baseline on carracing_cpu.py's experiment: LFA's 2-core CPU budget, so the two compare at the
same step budget and arithmetic (200k steps, bfloat16 compute; one SAC update per 8 transitions at batch
128 — see `lfa_jax.config.apply_cpu_budget`).
"""

from lfa_jax.config import baseline_config, load_config_file


def get_config():
  return baseline_config(load_config_file("carracing_cpu"), "sac_stack")
