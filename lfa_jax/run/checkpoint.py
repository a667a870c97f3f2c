"""Checkpoints through orbax, with the config that rebuilds the networks beside them.

A workdir holds (the rest of its layout: `lfa_jax.run.layout`):

    config.json          the resolved experiment config (written once, checked on resume)
    checkpoints/<step>/  orbax checkpoints: the train state, host-side counters (JSON)
                         and, optionally, the replay buffer

orbax writes each checkpoint into a temporary folder and renames it when complete,
so an interrupted or failed write (kill -9, disk full) never becomes the latest
checkpoint; `latest_step` only sees finished ones. The last `keep` checkpoints are
kept, and the best by evaluation return as well.

Integrity. Each checkpoint holds an `integrity` item, written inside the same
atomic save: sha256 digests of the train state's arrays, of the replay arrays and
of the host JSON. `restore` recomputes them and also checks that every float of the
train state is finite, so a garbled file raises `CheckpointError` naming the step
instead of loading silently. (Checkpoints written before the digests existed load
with the finiteness check only.) `restore_intact`, used to resume training, falls
back to the newest checkpoint that passes and moves the failed ones to
`corrupt_checkpoints/` beside `checkpoints/`, logging each step it skipped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Optional

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from orbax.checkpoint._src.checkpoint_managers import preservation_policy as pp

from lfa_jax import config as config_lib
from lfa_jax.errors import CheckpointError  # raised here; importers reach it as checkpoint.CheckpointError too

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
# Where `restore_intact` moves checkpoints that failed their integrity check.
QUARANTINE_DIR = "corrupt_checkpoints"
INTEGRITY_ITEM = "integrity"
# The checkpoint item (and digest key) of the replay; bin/pack.py leaves it out.
REPLAY_ITEM = "replay"
BEST_METRIC = "eval_return"
# Config fields that may change between a run and its resumption.
RESUMABLE_CHANGES = ("train.total_steps", "log.checkpoint_every", "log.pretrain_checkpoint_every", "log.keep",
                     "log.tensorboard", "eval.every",
                     "train.actor_mode", "train.env_workers",
                     "net.conv_impl", "net.compute_dtype",  # these two: same function, other kernels
                     "train.seed_exec",  # multi-seed execution: same numerics
                     "train.max_nonfinite_steps",  # when to give up on a diverged run
                     "log.machine")  # where the run (re)started: informational


class DiskFull(CheckpointError):
  """The workdir's filesystem ran out of space while the run wrote to it; the message says how much is needed."""


def no_space(e: BaseException) -> bool:
  """Whether `e`, or an exception it was raised from, is "No space left on device" (ENOSPC, or a quota's EDQUOT)."""
  import errno
  seen = set()
  while e is not None and id(e) not in seen:
    seen.add(id(e))
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
      return True
    if "No space left on device" in str(e):
      return True
    e = e.__cause__ or e.__context__
  return False


def _mib(n: float) -> str:
  return f"{n / 2**20:.1f} MiB"


def disk_full_error(workdir, what: str, need: Optional[int] = None, resume_from: Optional[int] = None) -> DiskFull:
  """The one-line error for a write that found no space left in `workdir`: what was written, the free space and the
  space the next checkpoint needs, and that the same command resumes."""
  try:
    free = _mib(shutil.disk_usage(workdir).free)
  except OSError:
    free = "unknown"
  needs = "" if need is None else f"; the next checkpoint needs about {_mib(need)}"
  since = "" if resume_from is None else f" from checkpoint {resume_from}"
  return DiskFull(f"no space left in {workdir} while writing {what} ({free} free{needs}): free space there (or "
                  f"lower log.keep), then run the same command to resume{since}")


def saved_algo(saved: Mapping[str, Any]) -> str:
  """The algorithm a saved config (or a checkpoint's host dict) belongs to."""
  return str(saved["algo"])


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


def has_checkpoint(workdir: str | os.PathLike) -> bool:
  """Whether `workdir` holds a finished checkpoint: a step folder (not one of orbax's temporary ones) under
  `checkpoints/`."""
  d = Path(workdir) / CHECKPOINT_DIR
  return d.is_dir() and any(p.name.isdigit() and p.is_dir() for p in d.iterdir())


def config_changes(old, config) -> dict:
  """{field: (value in `old`, value in `config`)} of every field that differs; both hold every field."""
  a, b = (_flatten(json.loads(json.dumps(config_to_dict(c), default=list))) for c in (old, config))
  return {k: (a[k], b[k]) for k in sorted(a) if a[k] != b[k]}


def check_config(workdir: str | os.PathLike, config) -> None:
  """Raises CheckpointError when `workdir` has checkpoints of another config; writes nothing.

  A workdir without a finished checkpoint is fresh: a config.json left there by a run
  that failed before its first checkpoint does not bind the next one.
  """
  path = Path(workdir) / CONFIG_FILE
  if not path.exists() or not has_checkpoint(workdir):
    return
  old = load_config(workdir)
  check_algo(old, config.algo, workdir)
  diff = {k: v for k, v in config_changes(old, config).items() if k not in RESUMABLE_CHANGES}
  if diff:
    details = "; ".join(f"{k}: {a!r} in the workdir, {b!r} now" for k, (a, b) in diff.items())
    raise CheckpointError(
        f"workdir {workdir} belongs to a different config ({details}). "
        f"Use a new --workdir, or pass the same config to resume.")


def check_writable(*dirs: str | os.PathLike) -> None:
  """Creates each folder and writes and removes a probe file in it; raises CheckpointError if that fails.

  Run at start, so a read-only workdir or checkpoints/ is reported before any training, not at the first save.
  """
  for d in dirs:
    d = Path(d)
    probe = d / f".write_probe.{os.getpid()}"
    try:
      d.mkdir(parents=True, exist_ok=True)
      probe.write_bytes(b"ok")
      probe.unlink()
    except OSError as e:
      raise CheckpointError(f"{d} is not writable ({type(e).__name__}: {e}); fix its permissions or free space, "
                            f"or pass another --workdir") from None


def write_config(workdir: str | os.PathLike, config) -> None:
  """Saves the resolved config, after checking it against the one already there (`check_config`)."""
  check_config(workdir, config)
  path = Path(workdir) / CONFIG_FILE
  new = json.loads(json.dumps(config_to_dict(config), default=list))
  write_json_atomic(path, new)


def write_json_atomic(path: str | os.PathLike, obj: Any, default=None) -> None:
  """Writes `obj` as JSON (indent 2, sorted keys) to `<path>.tmp`, then renames it over `path`.

  A reader never sees a half-written file: an interrupted write leaves the old file (or none).
  The parent folder is created. `default` is json.dumps's, for values JSON has no type for.
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=default))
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
  """The saved config as a validated ConfigDict (`lfa_jax.config.from_saved`: every key present, no other)."""
  return config_lib.from_saved(load_config_dict(workdir), Path(workdir) / CONFIG_FILE)


def _leaves(tree) -> list:
  return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def tree_digest(tree) -> str:
  """sha256 over the dtype, shape and bytes of every array leaf of `tree`, in tree order."""
  h = hashlib.sha256()
  for x in _leaves(tree):
    h.update(f"{x.dtype.str}{x.shape}".encode())
    h.update(np.ascontiguousarray(x).tobytes())
  return h.hexdigest()


def json_digest(obj) -> str:
  """sha256 of `obj` as canonical JSON (after a JSON round trip, so tuples and lists agree)."""
  return hashlib.sha256(json.dumps(json.loads(json.dumps(obj)), sort_keys=True).encode()).hexdigest()


def shape_mismatches(target, restored) -> list[str]:
  """'<path>: saved <shape>, expected <shape>' for each array leaf whose shape differs from the target's."""
  want = dict(jax.tree_util.tree_flatten_with_path(target)[0])
  bad = []
  for path, x in jax.tree_util.tree_flatten_with_path(restored)[0]:
    if path in want and np.shape(x) != np.shape(want[path]):
      bad.append(f"{jax.tree_util.keystr(path)}: saved {np.shape(x)}, expected {np.shape(want[path])}")
  return bad


def save_params(path: str | os.PathLike, params) -> None:
  """Writes `params` alone (no optimiser state) to the orbax folder `path`, replacing one there."""
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(Path(path).absolute(), serialization.to_state_dict(jax.device_get(params)), force=True)
  checkpointer.wait_until_finished()


def restore_params(path: str | os.PathLike, target):
  """The params that `save_params` wrote to `path`, restored into the structure of `target` (orbax errors pass)."""
  restored = ocp.StandardCheckpointer().restore(Path(path).absolute(),
                                                serialization.to_state_dict(jax.device_get(target)))
  return serialization.from_state_dict(target, restored)


def nonfinite_leaves(tree) -> list[str]:
  """Paths of the floating-point leaves of `tree` that hold a NaN or an infinity."""
  bad = []
  for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
    x = np.asarray(x)
    if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
      bad.append(jax.tree_util.keystr(path))
  return bad


def _check_metrics_files(directory: Path) -> None:
  """orbax reads every checkpoint's metrics/metrics when it opens a folder; a corrupt one is named here first."""
  if not directory.is_dir():
    return
  for step_dir in sorted(p for p in directory.iterdir() if p.name.isdigit() and p.is_dir()):
    path = step_dir / "metrics" / "metrics"
    if path.exists():
      try:
        json.loads(path.read_text())
      except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"checkpoint {step_dir.name} has a corrupt metrics file {path} ({type(e).__name__}: {e}); "
            f"delete the folder {step_dir} to fall back to the checkpoints before it, or start a new workdir"
        ) from None


class Checkpointer:
  """Saves and restores (train state, host state, replay) under `workdir/checkpoints`."""

  def __init__(self, workdir: str | os.PathLike, keep: int = 3, create: bool = True):
    self.directory = Path(workdir).absolute() / CHECKPOINT_DIR
    if not create and not self.directory.exists():
      raise CheckpointError(f"no checkpoints in {workdir} (expected {self.directory})")
    _check_metrics_files(self.directory)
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
    """Writes checkpoint `step` atomically, with the digests that `restore` checks (module docstring)."""
    state_dict = serialization.to_state_dict(jax.device_get(state))
    integrity = {"state": tree_digest(state_dict), "host": json_digest(dict(host))}
    items = {
        "state": ocp.args.StandardSave(state_dict),
        "host": ocp.args.JsonSave(dict(host)),
    }
    if replay is not None:
      items[REPLAY_ITEM] = ocp.args.StandardSave(dict(replay))
      integrity[REPLAY_ITEM] = tree_digest(dict(replay))
    items[INTEGRITY_ITEM] = ocp.args.JsonSave(integrity)
    metrics = None if eval_return is None else {BEST_METRIC: float(eval_return)}
    try:
      self.manager.save(int(step), args=ocp.args.Composite(**items), metrics=metrics, force=True)
      self.manager.wait_until_finished()
    except Exception as e:  # orbax wraps the OSError of a full disk in its own types
      if not no_space(e):
        raise
      for tmp in self.directory.glob(f"{int(step)}.orbax-checkpoint-tmp*"):  # the half-written copy: free its space
        shutil.rmtree(tmp, ignore_errors=True)
      need = sum(x.nbytes for x in _leaves(state_dict)) + sum(x.nbytes for x in _leaves(dict(replay or {})))
      try:
        self.manager.reload()
        latest = self.latest_step()
      except Exception:  # pylint: disable=broad-except  # the message only names it
        latest = None
      raise disk_full_error(self.directory.parent, f"checkpoint {step}", need, latest) from None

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
    has_replay = (item_dir / REPLAY_ITEM).exists()
    if with_replay and has_replay:
      items[REPLAY_ITEM] = ocp.args.StandardRestore()
    has_integrity = (item_dir / INTEGRITY_ITEM).exists()
    if has_integrity:
      items[INTEGRITY_ITEM] = ocp.args.JsonRestore()
    fix = "Delete that step folder to fall back to an earlier one, or start a new workdir."
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**items))
      state = serialization.from_state_dict(target_state, restored["state"])
    except Exception as e:  # orbax raises many types for truncated or altered files
      raise CheckpointError(
          f"checkpoint {step} ({item_dir}) is corrupt or does not match this config ({type(e).__name__}: {e}). "
          f"{fix}") from e
    replay = restored[REPLAY_ITEM] if (with_replay and has_replay) else None
    if has_integrity:
      want = restored[INTEGRITY_ITEM]
      got = {"state": tree_digest(restored["state"]), "host": json_digest(dict(restored["host"]))}
      if replay is not None and REPLAY_ITEM in want:
        got[REPLAY_ITEM] = tree_digest(dict(replay))
      bad = sorted(k for k in got if want.get(k) != got[k])
      if bad:
        raise CheckpointError(f"checkpoint {step} ({item_dir}) is corrupt: the sha256 of its {' and '.join(bad)} "
                              f"does not match the one saved with it. {fix}")
    bad = shape_mismatches(target, restored["state"])
    if bad:
      raise CheckpointError(f"checkpoint {step} ({item_dir}) does not match this config: "
                            f"{'; '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}. Load it with the config it "
                            f"was saved with (its workdir's config.json), or start a new workdir.")
    bad = nonfinite_leaves(restored["state"])
    if bad:
      raise CheckpointError(f"checkpoint {step} ({item_dir}) is corrupt: non-finite values in "
                            f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}. {fix}")
    return state, dict(restored["host"]), replay

  def restore_host(self, step: int) -> dict:
    """The host record (counters, env steps, metrics) saved with checkpoint `step`, without its arrays."""
    if step not in self.all_steps():
      raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; have {self.all_steps()}")
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(host=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many types for truncated or altered files
      raise CheckpointError(f"checkpoint {step} ({self.directory / str(step)}) has no readable host record "
                            f"({type(e).__name__}: {e})") from e
    return dict(restored["host"])

  def saved_digests(self, step: int) -> dict:
    """The sha256 digests saved with checkpoint `step` ({} for a checkpoint from before them)."""
    if not (self.directory / str(step) / INTEGRITY_ITEM).exists():
      return {}
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**{INTEGRITY_ITEM: ocp.args.JsonRestore()}))
    except Exception as e:  # orbax raises many types for truncated or altered files
      raise CheckpointError(f"checkpoint {step} ({self.directory / str(step)}) has no readable digests "
                            f"({type(e).__name__}: {e})") from e
    return dict(restored[INTEGRITY_ITEM])

  def restore_intact(self, target_state, with_replay: bool = True):
    """(step, state, host, replay) of the newest checkpoint that restores intact; None without checkpoints.

    For resuming training: a checkpoint that fails `restore` is skipped with a warning, and
    once an intact one is found the skipped ones move to `corrupt_checkpoints/` (so their step
    numbers are free for the next saves). Raises CheckpointError when none is intact.
    """
    steps = sorted(self.all_steps(), reverse=True)
    if not steps:
      return None
    errors = []
    for step in steps:
      try:
        state, host, replay = self.restore(target_state, step, with_replay=with_replay)
      except CheckpointError as e:
        log.warning("skipping checkpoint %d: %s", step, e)
        errors.append((step, e))
        continue
      for bad, _ in errors:
        self._quarantine(bad)
      if errors:
        log.warning("resuming from checkpoint %d; skipped corrupt checkpoint(s) %s (moved to %s)", step,
                    [b for b, _ in errors], self.directory.parent / QUARANTINE_DIR)
      return step, state, host, replay
    raise CheckpointError(f"no intact checkpoint in {self.directory}: " + "; ".join(str(e) for _, e in errors)
                          + " Start a new workdir.")

  def _quarantine(self, step: int) -> None:
    dest = self.directory.parent / QUARANTINE_DIR / f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(self.directory / str(step)), str(dest))
    self.manager.reload()

  def close(self) -> None:
    self.manager.close()
