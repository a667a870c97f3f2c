"""The plain nested-dict copy of a config that a jitted update step closes over."""

from __future__ import annotations

from typing import Any, Mapping


def freeze_config(config: Mapping[str, Any]) -> dict:
  """A plain nested dict copy of the config, so the jitted closures never see later mutations."""
  if hasattr(config, "to_dict"):
    config = config.to_dict()
  return {k: freeze_config(v) if isinstance(v, Mapping) else v for k, v in config.items()}
