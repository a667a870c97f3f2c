"""Which agent module and class trains each `config.algo`: `module(algo)`, `agent_class(algo)`, `make_agent`."""

from __future__ import annotations

import importlib

from lfa_jax.config import ALGOS
from lfa_jax.errors import ConfigError

# The agent class of each algo module, by name (each implements `lfa_jax.run.loop.Agent`).
AGENT_CLASSES = {"lfa": "LFAAgent", "ppo_stack": "PPOStackAgent", "sac_stack": "SACStackAgent"}


def module(algo: str):
  """The module of `algo`."""
  if algo not in ALGOS:
    raise ConfigError(f"unknown algo {algo!r}; expected one of {ALGOS}")
  return importlib.import_module(f"lfa_jax.agents.{algo}")


def agent_class(algo: str) -> type:
  """The agent class of `algo` (`AGENT_CLASSES`)."""
  return getattr(module(algo), AGENT_CLASSES[algo])


def make_agent(config, seeds, seed_exec: str):
  """The agent of `config.algo` over `seeds` (the loop's agent factory)."""
  return agent_class(config.get("algo", "lfa"))(config, seeds, seed_exec)
