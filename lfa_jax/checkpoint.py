"""Checkpoints through orbax, with the config that rebuilds the networks beside them.

A workdir holds:

    config.json          the resolved experiment config (written once, checked on resume)
    checkpoints/<step>/  orbax checkpoints: the train state, host-side counters (JSON)
                         and, optionally, the replay buffer
    metrics.jsonl        one JSON object a line (see `lfa_jax.metrics`)

orbax writes each checkpoint into a temporary folder and renames it when complete,
so an interrupted or failed write (kill -9, disk full) never becomes the latest
checkpoint; `latest_step` only sees finished ones. The last `keep` checkpoints are
kept, and the best by evaluation return as well.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from orbax.checkpoint._src.checkpoint_managers import preservation_policy as pp

from lfa_jax import config as config_lib

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
BEST_METRIC = "eval_return"
# Config fields that may change between a run and its resumption.
RESUMABLE_CHANGES = ("train.total_steps", "log.checkpoint_every", "log.keep", "log.tensorboard", "eval.every",
                     "train.actor_mode", "train.env_workers",
                     "net.conv_impl", "net.compute_dtype",  # these two: same function, other kernels
                     "train.seed_exec",  # multi-seed execution: same numerics
                     "log.machine")  # where the run (re)started: informational


class CheckpointError(RuntimeError):
  """A checkpoint or workdir cannot be used; the message says why and what to do."""


# Workdirs written before `algo` existed hold LFA runs.
DEFAULT_ALGO = "lfa"


def saved_algo(saved: Mapping[str, Any]) -> str:
  """The algorithm a saved config (or a checkpoint's host dict) belongs to."""
  return str(saved.get("algo", DEFAULT_ALGO))


def check_algo(saved: Mapping[str, Any], expected: str, where: Any = "") -> None:
  """Raises CheckpointError when `saved` (config or host dict) is another algorithm's."""
  got = saved_algo(saved)
  if got != expected:
    raise CheckpointError(
        f"{where} holds a checkpoint of algo {got!r}, but it is being loaded as {expected!r}. "
        f"Load it with a config whose algo is {got!r} (bin/evaluate.py reads the algo from its config.json), "
        f"or use another workdir.")


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, Mapping):
      out.update(_flatten(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
  return out


def config_to_dict(config) -> dict:
  return config.to_dict() if hasattr(config, "to_dict") else dict(config)


def write_config(workdir: str | os.PathLike, config) -> None:
  """Saves the resolved config, or checks it against the one already there."""
  path = Path(workdir) / CONFIG_FILE
  new = json.loads(json.dumps(config_to_dict(config), default=list))
  if path.exists():
    old = load_config_dict(workdir)
    check_algo(old, new.get("algo", DEFAULT_ALGO), workdir)
    a, b = _flatten(old), _flatten(new)
    # A key added to the default config after the workdir was written is no difference at its default value.
    defaults = _flatten(json.loads(json.dumps(config_lib.default_config().to_dict(), default=list)))
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES
                  and not (k not in a and k in defaults and b.get(k) == defaults[k]))
    if diff:
      details = "; ".join(f"{k}: {a.get(k)!r} in the workdir, {b.get(k)!r} now" for k in diff)
      raise CheckpointError(
          f"workdir {workdir} belongs to a different config ({details}). "
          f"Use a new --workdir, or pass the same config to resume.")
  Path(workdir).mkdir(parents=True, exist_ok=True)
  tmp = path.with_suffix(".json.tmp")
  tmp.write_text(json.dumps(new, indent=2, sort_keys=True))
  os.replace(tmp, path)


def load_config_dict(workdir: str | os.PathLike) -> dict:
  path = Path(workdir) / CONFIG_FILE
  if not path.exists():
    raise CheckpointError(f"no {CONFIG_FILE} in {workdir}: not a training workdir (expected {path})")
  try:
    return json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise CheckpointError(f"{path} is corrupt ({e}); restore it from a backup or start a new workdir") from e


def load_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
  """The saved config as a ConfigDict, lists turned back into tuples."""
  def to_tuples(d):
    return {k: to_tuples(v) if isinstance(v, dict) else (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
  return ml_collections.ConfigDict(to_tuples(load_config_dict(workdir)))


class Checkpointer:
  """Saves and restores (train state, host state, replay) under `workdir/checkpoints`."""

  def __init__(self, workdir: str | os.PathLike, keep: int = 3, create: bool = True):
    self.directory = Path(workdir).absolute() / CHECKPOINT_DIR
    if not create and not self.directory.exists():
      raise CheckpointError(f"no checkpoints in {workdir} (expected {self.directory})")
    policy = pp.AnyPreservationPolicy([
        pp.LatestN(n=keep),
        pp.BestN(get_metric_fn=lambda m: m[BEST_METRIC], n=1, keep_checkpoints_without_metrics=False),
    ])
    # best_fn makes orbax write each checkpoint's metrics to disk (without it they live only in
    # memory, so a resumed run forgets which checkpoint was best) and makes best_step() use them.
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policy, best_fn=lambda m: m[BEST_METRIC], best_mode="max",
        enable_async_checkpointing=False, create=create)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> Optional[int]:
    return self.manager.latest_step()

  def best_step(self) -> Optional[int]:
    return self.manager.best_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(self, step: int, state, host: Mapping[str, Any], replay: Optional[Mapping[str, np.ndarray]] = None,
           eval_return: Optional[float] = None) -> None:
    items = {
        "state": ocp.args.StandardSave(serialization.to_state_dict(jax.device_get(state))),
        "host": ocp.args.JsonSave(dict(host)),
    }
    if replay is not None:
      items["replay"] = ocp.args.StandardSave(dict(replay))
    metrics = None if eval_return is None else {BEST_METRIC: float(eval_return)}
    self.manager.save(int(step), args=ocp.args.Composite(**items), metrics=metrics, force=True)
    self.manager.wait_until_finished()

  def restore(self, target_state, step: Optional[int] = None, with_replay: bool = True):
    """Returns (state, host, replay or None) of `step` (default: the latest).

    `target_state` is a freshly initialised train state: it gives the structure,
    shapes and static fields (the network spec) that the arrays are restored into.
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f"no finished checkpoint in {self.directory}")
    if step not in self.all_steps():
      raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; have {self.all_steps()}")
    target = serialization.to_state_dict(jax.device_get(target_state))
    item_dir = self.directory / str(step)
    items = {"state": ocp.args.StandardRestore(target), "host": ocp.args.JsonRestore()}
    has_replay = (item_dir / "replay").exists()
    if with_replay and has_replay:
      items["replay"] = ocp.args.StandardRestore()
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**items))
      state = serialization.from_state_dict(target_state, restored["state"])
    except Exception as e:  # orbax raises many types for truncated or altered files
      raise CheckpointError(
          f"checkpoint {item_dir} is corrupt or does not match this config ({type(e).__name__}: {e}). "
          f"Delete that step folder to fall back to an earlier one, or start a new workdir.") from e
    replay = restored["replay"] if (with_replay and has_replay) else None
    return state, dict(restored["host"]), replay

  def close(self) -> None:
    self.manager.close()
