"""carracing_sac_stack within a 2-core CPU budget. Changed values, and why:

* train.total_steps 1M -> 200k: LFA's CPU budget (lfa_jax.config.apply_cpu_budget), same step budget.
* sac.update_every 1 -> 8: one SAC update (encoder forward + backward at the batch below, plus two
  forward passes over the next stacks) costs on the order of a second on 2 cores (SPEC: encoder
  forward + backward ~400 ms at batch 64), so 200k updates would take days; 25k updates fit a day.
* sac.batch 256 -> 128: halves the cost of each of those updates.
Everything else (replay 100k, tau, temperature, optimiser, learning_starts) stays.
"""

from lfa_jax.config import load_config_file


def get_config():
  c = load_config_file("carracing_sac_stack")
  c.train.total_steps = 200_000
  c.sac.update_every = 8
  c.sac.batch = 128
  return c
