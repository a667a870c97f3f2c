"""The on-disk layout of a training run, the same for every algorithm and any number of seeds.

    <workdir>/
      config.json            the run's config (its `seed` field is the first seed)
      seeds.json             {"seeds": [...]}: checked on resume
      checkpoints/<n>/       orbax: the train state stacked over the seeds [S, ...], the host
                             counters of the loop and of every seed, every seed's replay
      seed_<s>/config.json   the config of seed s alone (for plots and tools that read one run)
      seed_<s>/metrics.jsonl that seed's log
      summary.json           seeds, env steps, wall-clock, last / best evaluation per seed

A run of one seed is S = 1. A reader opens a folder once (`Workdir.open`): a run of this
layout, or an exported folder (config.json and params/ of one seed). A folder of another
layout, or a config.json of another version, is refused with a one-line error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import numpy as np

from lfa_jax.errors import MissingPathError, UsageError
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import metrics as metrics_lib
from lfa_jax.run import seeds as seeds_lib

SEEDS_FILE = "seeds.json"
SUMMARY_FILE = "summary.json"
# The one-writer lock of a workdir while a training process has it open (`WorkdirLock`).
LOCK_FILE = "train.lock"
DONE = "done"  # the stage a finished run's checkpoints record (lfa_jax.run.loop.DONE)
# A finished run packed with its final params alone (pack(params_only=True)) has no checkpoints/;
# each seed_<s>/ holds params/ (orbax, params only) and params.json (the checkpoint they came from).
PARAMS_DIR = "params"
PARAMS_RECORD = "params.json"


class WorkdirLocked(ckpt_lib.CheckpointError):
  """Another training process has the workdir open; the message names it (pid, host, start time)."""


def _proc_start(pid: int) -> Optional[str]:
  """The start time of process `pid` in clock ticks since boot (Linux), to tell a reused pid apart; None elsewhere."""
  try:
    return Path(f"/proc/{int(pid)}/stat").read_text().rsplit(")", 1)[1].split()[19]
  except (OSError, IndexError, ValueError):
    return None


def _pid_alive(pid: int, proc_start: Optional[str]) -> bool:
  """Whether process `pid` of this host still runs, and is the one that wrote `proc_start` (not a reused pid)."""
  try:
    os.kill(int(pid), 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # alive, another user's
    pass
  now = _proc_start(pid)
  return proc_start is None or now is None or now == proc_start


def _holder_text(holder: dict) -> str:
  return f"pid {holder.get('pid')} on host {holder.get('host')}, started {holder.get('started')}"


class WorkdirLock:
  """One training process per workdir: an exclusive `fcntl.flock` on `<workdir>/train.lock`, which names its holder.

  The flock goes with the process (kill -9 included), so on one host a lock file nobody holds
  was left by a process that is gone: the next start takes it over and says whose it was. The
  file's JSON (pid, host, start time) names the holder in the refusal. A file written on another
  host (a shared filesystem, where flock may not reach across hosts) whose process cannot be
  checked from here is refused, with the file to delete once that process has ended, unless a
  caller that knows that host is gone (a Ray task whose node was lost) frees it first
  (`free_from_lost_host`).
  """

  def __init__(self, workdir: str | os.PathLike):
    self.path = Path(workdir) / LOCK_FILE
    self._fd: Optional[int] = None
    self._made: list[Path] = []

  def acquire(self) -> None:
    import fcntl
    import logging
    import socket
    import time

    workdir = self.path.parent
    made, p = [], workdir.absolute()
    while not p.exists():
      made.append(p)
      p = p.parent
    try:
      workdir.mkdir(parents=True, exist_ok=True)
      for _ in range(10):  # a holder that releases between our open and our flock unlinks the file: open again
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
          fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
          holder = self._read(fd)
          os.close(fd)
          raise WorkdirLocked(
              f"{workdir} is in use by another training process ({_holder_text(holder)}): wait for it to end, or "
              f"stop it (its last checkpoint resumes with the same command), or pass another --workdir") from None
        try:
          same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
          same = False
        if same:
          break
        os.close(fd)
      else:
        raise WorkdirLocked(f"could not lock {self.path}: other processes keep replacing it")
    except OSError as e:
      self._remove_made(made)
      raise ckpt_lib.CheckpointError(f"{workdir} is not writable ({type(e).__name__}: {e}); fix its permissions "
                                     f"or free space, or pass another --workdir") from None
    holder = self._read(fd)
    host = socket.gethostname()
    if holder:  # left by a process that did not release it
      pid = int(holder.get("pid", -1))
      if holder.get("host") != host or (pid != os.getpid() and _pid_alive(pid, holder.get("proc_start"))):
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        raise WorkdirLocked(
            f"{workdir} holds the lock of {_holder_text(holder)}, which this host cannot check: if that process "
            f"has ended, delete {self.path} and run again; else wait for it or pass another --workdir")
      logging.getLogger(__name__).warning("taking over the lock %s of %s, which is gone", self.path,
                                          _holder_text(holder))
    record = {"pid": os.getpid(), "host": host, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "proc_start": _proc_start(os.getpid())}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(record).encode(), 0)
    os.fsync(fd)
    self._fd, self._made = fd, made

  def free_from_lost_host(self, expected: dict, reason: str) -> bool:
    """Removes the lock file of a process on another host that the caller knows is gone; the next acquire() takes it.

    For a launcher that can tell a lost host from a live one (grid.py asks Ray which nodes are
    alive): acquire() alone refuses any other host's lock. `expected` is the record the caller
    read and judged; the file is removed only while it still holds exactly that record and no
    process of this host holds its flock, so a lock taken since is left alone. Logs a warning
    naming the holder and `reason`. Returns whether it removed the file.
    """
    import fcntl
    import logging
    import socket

    if not expected or expected.get("host") in (None, socket.gethostname()):
      raise ValueError(f"free_from_lost_host takes another host's lock record, got {expected!r}")
    try:
      fd = os.open(self.path, os.O_RDWR)
    except FileNotFoundError:
      return False
    try:
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:  # held by a live process: acquire() refuses, naming it
        return False
      try:
        if self._read(fd) != expected or os.fstat(fd).st_ino != os.stat(self.path).st_ino:
          return False
        logging.getLogger(__name__).warning("taking over the lock %s of %s: %s", self.path, _holder_text(expected),
                                            reason)
        self.path.unlink()
        return True
      finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
    except FileNotFoundError:  # removed between our open and stat: the lock is free
      return False
    finally:
      os.close(fd)

  @staticmethod
  def _read(fd: int) -> dict:
    try:
      text = os.pread(fd, 1 << 16, 0).decode()
      return json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
      return {"pid": "?", "host": "?", "started": "? (unreadable lock file)"}

  @staticmethod
  def _remove_made(made: list) -> None:
    for d in made:  # innermost first: folders created for the lock alone
      try:
        d.rmdir()
      except OSError:
        break

  @property
  def held(self) -> bool:
    return self._fd is not None

  def release(self) -> None:
    """Removes the lock file, then drops the flock (a process that opened the old file sees it replaced)."""
    import fcntl

    if self._fd is None:
      return
    fd, self._fd = self._fd, None
    try:
      self.path.unlink(missing_ok=True)
    finally:
      fcntl.flock(fd, fcntl.LOCK_UN)
      os.close(fd)
    self._remove_made(self._made)


def read_lock(workdir: str | os.PathLike) -> Optional[dict]:
  """The holder recorded in a workdir's lock file (None: no lock file)."""
  path = Path(workdir) / LOCK_FILE
  try:
    return json.loads(path.read_text())
  except FileNotFoundError:
    return None
  except ValueError:
    return {}


def check_out_file(path: str | os.PathLike, flag: str = "--out") -> Path:
  """Raises MissingPathError unless the folder of the file `path` exists and is a writable folder: checked before
  work whose result would be written there is done."""
  folder = Path(path).absolute().parent
  if not folder.is_dir():
    raise MissingPathError(f"{flag} {path}: the folder {folder} does not exist; create it first or pass another path")
  if not os.access(folder, os.W_OK):
    raise UsageError(f"{flag} {path}: the folder {folder} is not writable; pass another path")
  return Path(path)


def seed_dir(workdir: str | os.PathLike, seed: int) -> Path:
  return Path(workdir) / f"seed_{int(seed)}"


def is_run(workdir: str | os.PathLike) -> bool:
  """A training workdir of this layout (it has seeds.json), as opposed to an exported folder or anything else."""
  return (Path(workdir) / SEEDS_FILE).exists()


def _read_seeds_file(path: Path) -> list[int]:
  try:
    seeds = json.loads(path.read_text())["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                           for s in seeds):
      raise ValueError(seeds)
  except (ValueError, KeyError, TypeError):
    raise ckpt_lib.CheckpointError(
        f"{path} must hold {{\"seeds\": [the run's integer seeds]}}, e.g. {{\"seeds\": [0, 42]}}; it holds "
        f"{path.read_text()[:200]!r}. Restore it from the run it came from") from None
  return seeds


class Workdir:
  """A folder of saved agents, opened once: its validated config, its seeds and where its files lie.

  Two layouts (the module docstring has the first):

    a run        seeds.json, config.json, checkpoints/ (the state stacked over the seeds) or, packed
                 params-only, each seed_<s>/params/ and params.json; seed_<s>/metrics.jsonl
    an export    config.json and params/: one seed's params (`lfa_jax.run.export.export_params`), with
                 the metrics.jsonl of the run it came from when there is one

  `Workdir.open(path)` reads config.json (through `lfa_jax.config.from_saved`, which refuses a config
  of another version in one line) and seeds.json once; evaluation, export, the planner, the reports
  and the plots read everything else through the object.
  """

  def __init__(self, path: Path, config, seeds: list[int], exported: bool):
    self.path, self.config, self.seeds, self.exported = Path(path), config, list(seeds), exported

  @classmethod
  def open(cls, path: str | os.PathLike) -> "Workdir":
    path = Path(path)
    if not path.is_dir():
      raise MissingPathError(f"{path} does not exist; pass a training workdir or an exported params folder")
    if is_run(path):
      return cls(path, ckpt_lib.load_config(path), _read_seeds_file(path / SEEDS_FILE), exported=False)
    if (path / PARAMS_DIR).is_dir() and (path / ckpt_lib.CONFIG_FILE).exists():
      config = ckpt_lib.load_config(path)
      return cls(path, config, [int(config.seed)], exported=True)
    raise ckpt_lib.CheckpointError(
        f"{path} is neither a training workdir (no {SEEDS_FILE}) nor an exported folder (no {ckpt_lib.CONFIG_FILE} "
        f"beside {PARAMS_DIR}/): pass the folder bin/train.py, bin/pack.py or export_params wrote")

  @classmethod
  def of(cls, workdir) -> "Workdir":
    """`workdir` itself when it is open already, else `Workdir.open(workdir)`."""
    return workdir if isinstance(workdir, Workdir) else cls.open(workdir)

  def __repr__(self) -> str:
    return f"Workdir({str(self.path)!r}, seeds={self.seeds}{', exported' if self.exported else ''})"

  def __str__(self) -> str:
    return str(self.path)

  def __fspath__(self) -> str:
    return str(self.path)

  @property
  def algo(self) -> str:
    return str(self.config.algo)

  def seed_dir(self, seed: int) -> Path:
    return seed_dir(self.path, seed)

  def seed_config(self, seed: int):
    """The config of seed `seed` alone (its `seed` field set)."""
    return seeds_lib.seed_config(self.config, seed)

  def saved_seed_config(self, seed: int):
    """The seed_<s>/config.json of `seed` (read when asked: a merged run's pieces may have run at other compute
    dtypes, on other machines); `seed_config(seed)` where there is none."""
    if (self.seed_dir(seed) / ckpt_lib.CONFIG_FILE).exists():
      return ckpt_lib.load_config(self.seed_dir(seed))
    return self.seed_config(seed)

  def seed_at(self, index: int) -> int:
    """The seed at position `index` of the seeds, with a clear error when out of range."""
    if not 0 <= index < len(self.seeds):
      raise ckpt_lib.CheckpointError(f"--seed_index {index} is out of range: {self.path} holds seeds {self.seeds} "
                                     f"(indices 0..{len(self.seeds) - 1})")
    return self.seeds[index]

  def only_index(self, index: Optional[int]) -> int:
    """`index`, or 0 for a folder of one seed; a folder of several needs one (bin/evaluate.py --seed_index)."""
    if index is None:
      if len(self.seeds) > 1:
        raise ckpt_lib.CheckpointError(f"{self.path} is a multi-seed workdir (seeds {self.seeds}): pass --seed_index i")
      return 0
    self.seed_at(index)
    return index

  def metrics_path(self, seed: Optional[int] = None) -> Path:
    """The metrics.jsonl of one seed (default: the first); an exported folder's sits at its top."""
    if self.exported:
      return self.path / metrics_lib.METRICS_FILE
    return self.seed_dir(self.seeds[0] if seed is None else seed) / metrics_lib.METRICS_FILE

  def read_metrics(self, seed: Optional[int] = None) -> list[dict]:
    return metrics_lib.read_metrics(self.metrics_path(seed))

  def summary(self) -> Optional[dict]:
    return read_summary(self.path)

  @property
  def checkpoint_dir(self) -> Path:
    return self.path / ckpt_lib.CHECKPOINT_DIR

  def params_dir(self, seed: int) -> Path:
    """Where the params of `seed` lie without a checkpoint: an export's params/, a packed seed's seed_<s>/params/."""
    return self.path / PARAMS_DIR if self.exported else self.seed_dir(seed) / PARAMS_DIR

  def params_record(self, seed: int) -> Optional[dict]:
    """The params.json of `seed` in a params-only pack (no checkpoints/), else None."""
    path = self.seed_dir(seed) / PARAMS_RECORD
    if self.exported or self.checkpoint_dir.exists() or not path.exists():
      return None
    try:
      return json.loads(path.read_text())
    except json.JSONDecodeError as e:
      raise ckpt_lib.CheckpointError(f"{path} is corrupt ({e}); pack the run again") from e

  @property
  def final_eval_dir(self) -> Path:
    return self.path / FINAL_EVAL_DIR


def read_seeds(workdir) -> list[int]:
  """The seeds of a workdir (`Workdir`, or its path: a run's seeds.json is read alone)."""
  if not isinstance(workdir, Workdir) and is_run(workdir):
    return _read_seeds_file(Path(workdir) / SEEDS_FILE)
  return list(Workdir.of(workdir).seeds)


def seed_index(workdir, index: int) -> int:
  """The seed at position `index` of a workdir's seeds, with a clear error when out of range."""
  return Workdir.of(workdir).seed_at(index)


def metrics_path(workdir, seed: Optional[int] = None) -> Path:
  """The metrics.jsonl of one seed of a workdir (default: the first). Given a path, config.json is not read, so a
  run still being written can be followed; a folder without seeds.json is read as an export (its log at the top)."""
  if isinstance(workdir, Workdir):
    return workdir.metrics_path(seed)
  if not is_run(workdir):
    return Path(workdir) / metrics_lib.METRICS_FILE
  return seed_dir(workdir, read_seeds(workdir)[0] if seed is None else seed) / metrics_lib.METRICS_FILE


def read_metrics(workdir, seed: Optional[int] = None) -> list[dict]:
  return metrics_lib.read_metrics(metrics_path(workdir, seed))


def read_summary(workdir: str | os.PathLike) -> Optional[dict]:
  path = Path(workdir) / SUMMARY_FILE
  return json.loads(path.read_text()) if path.exists() else None


# ----------------------------------------------------------------------------- restoring a seed's params


def load_params(agents, workdir, index: int = 0, step: Optional[int] = None):
  """(config of that seed, params, source) of the seed at position `index` of a workdir's seeds.

  Any algorithm; `workdir` a `Workdir` or its path. `step`: a checkpoint number (default: the
  best by evaluation return, else the latest). `agents`: the `lfa_jax.agents` package, whose
  `module(algo).build_state` gives the state to restore into.
  """
  import jax
  import jax.numpy as jnp

  wd = Workdir.of(workdir)
  seed = wd.seed_at(index)
  config = wd.seed_config(seed)
  if wd.exported:
    return _load_exported_params(agents, wd, step)
  record = wd.params_record(seed)
  if record is not None:
    return _load_packed_params(agents, wd, seed, step, record)
  if not wd.checkpoint_dir.exists():
    raise ckpt_lib.CheckpointError(f"no checkpoints in {wd.path} (expected {wd.checkpoint_dir})")
  single = agents.module(wd.algo).build_state(config)
  target = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(wd.seeds), *a.shape)), single)
  checkpointer = ckpt_lib.Checkpointer(wd.path, create=False)
  try:
    if step is None:
      step = checkpointer.best_step() or checkpointer.latest_step()
    state, host, _ = checkpointer.restore(target, step, with_replay=False)
  finally:
    checkpointer.close()
  ckpt_lib.check_algo(host, wd.algo, checkpointer.directory / str(step))
  params = seeds_lib.index(state.params, wd.seeds.index(seed))
  where = f"{checkpointer.directory / str(step)}" + (f" seed {seed}" if len(wd.seeds) > 1 else "")
  return config, params, f"{where} (env step {host['env_steps']})"


def _load_exported_params(agents, wd: Workdir, step: Optional[int]):
  if step is not None:
    raise ckpt_lib.CheckpointError(f"{wd.path} is an exported folder: it holds one set of params, not checkpoint "
                                   f"{step}; leave --step out")
  target = agents.module(wd.algo).build_state(wd.config)
  path = wd.params_dir(wd.seeds[0])
  try:
    params = ckpt_lib.restore_params(path, target.params)
  except Exception as e:
    raise ckpt_lib.CheckpointError(f"exported params in {path} are corrupt or do not match "
                                   f"{wd.path / ckpt_lib.CONFIG_FILE} ({type(e).__name__}: {e})") from e
  return wd.config, params, str(path)


def _load_packed_params(agents, wd: Workdir, seed: int, step: Optional[int], record: dict):
  if step is not None and int(step) != record["checkpoint_step"]:
    raise ckpt_lib.CheckpointError(
        f"{wd.path} holds the final params of each seed alone (checkpoint {record['checkpoint_step']} of the "
        f"run), not checkpoint {step}: leave --step out")
  config = wd.seed_config(seed)
  target = agents.module(wd.algo).build_state(config).params
  path = wd.params_dir(seed).absolute()
  try:
    params = ckpt_lib.restore_params(path, target)
  except Exception as e:
    raise ckpt_lib.CheckpointError(f"packed params in {path} are corrupt or do not match {wd.path / ckpt_lib.CONFIG_FILE} "
                                   f"({type(e).__name__}: {e}); pack the run again") from e
  digest = ckpt_lib.tree_digest(params)
  if digest != record.get("params_sha256"):
    raise ckpt_lib.CheckpointError(f"packed params in {path} are corrupt: their sha256 {digest[:12]} is not the "
                                   f"{str(record.get('params_sha256'))[:12]} in {PARAMS_RECORD}; pack the run again")
  return config, params, f"{path} (checkpoint {record['checkpoint_step']}, env step {record['env_steps']})"


# ----------------------------------------------------------------------------- packing a run for a commit

def dir_bytes(path: Path) -> int:
  """Bytes of the regular files under `path`, symlinks neither counted nor followed."""
  total = 0
  for folder, _, files in os.walk(path):
    for n in files:
      f = Path(folder) / n
      if not f.is_symlink() and f.is_file():
        total += f.stat().st_size
  return total


# What `pack` copies of a run folder, and nothing else: these files at its top, final_eval/*.json, and per
# seed_<s>/ of its seeds.json these files and folders.
_RUN_FILES = (ckpt_lib.CONFIG_FILE, SEEDS_FILE, SUMMARY_FILE, "forked_from.json", "split_from.json")
_SEED_FILES = (ckpt_lib.CONFIG_FILE, metrics_lib.METRICS_FILE, PARAMS_RECORD)
_SEED_TREES = (PARAMS_DIR, "tb")  # exported params (a params-only pack), TensorBoard event files
# Files of a folder that holds runs (bin/ablate.py's record of its variants).
_CONTAINER_FILES = ("ablate.json",)


class _NamedCopy:
  """Copies named files and folders from `src` to `dest`; a symlink is never followed: it is skipped, with a
  warning naming it, and listed in `skipped`."""

  def __init__(self, src: Path, dest: Path):
    self.src, self.dest = src, dest
    self.skipped: list[str] = []
    self.bytes = 0

  def _skip_link(self, path: Path) -> bool:
    if not path.is_symlink():
      return False
    import logging
    text = f"{path} (a symlink to {os.readlink(path)})"
    if text not in self.skipped:
      logging.getLogger(__name__).warning("pack: skipping %s: a pack copies no symlinks", text)
      self.skipped.append(text)
    return True

  def scan(self) -> None:
    """Names every symlink under src (none is copied, named by the layout or not), without following one."""
    for folder, dirs, files in os.walk(self.src):
      for n in sorted(dirs + files):
        self._skip_link(Path(folder) / n)

  def _linked_parent(self, path: Path) -> bool:
    """Whether a folder between src and `path` is a symlink (then nothing under it is copied)."""
    return any((self.src / parent).is_symlink() for parent in path.relative_to(self.src).parents[:-1])

  def file(self, path: Path) -> None:
    import shutil
    if self._linked_parent(path) or self._skip_link(path) or not path.is_file():
      return
    out = self.dest / path.relative_to(self.src)
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(path, out, follow_symlinks=False)
    self.bytes += path.stat().st_size

  def tree(self, path: Path, leave=()) -> None:
    """Copies folder `path`, leaving out its top-level entries named in `leave`."""
    if self._linked_parent(path) or self._skip_link(path) or not path.is_dir():
      return
    for folder, dirs, files in os.walk(path):
      folder = Path(folder)
      top = folder == path
      dirs[:] = [n for n in dirs if not (top and n in leave) and not self._skip_link(folder / n)]
      (self.dest / folder.relative_to(self.src)).mkdir(parents=True, exist_ok=True)
      for n in files:
        if not (top and n in leave):
          self.file(folder / n)

  def run(self, run: Path, steps=()) -> None:
    """A run folder: its named files, its seeds' folders, and checkpoints `steps` without their replay."""
    for n in _RUN_FILES:
      self.file(run / n)
    for f in sorted((run / FINAL_EVAL_DIR).glob("*.json")) if not (run / FINAL_EVAL_DIR).is_symlink() else []:
      self.file(f)
    self._skip_link(run / FINAL_EVAL_DIR)
    if is_run(run) and not (run / SEEDS_FILE).is_symlink():
      for seed in _read_seeds_file(run / SEEDS_FILE):
        d = seed_dir(run, seed)
        if self._skip_link(d):
          continue
        for n in _SEED_FILES:
          self.file(d / n)
        for n in _SEED_TREES:
          self.tree(d / n)
    for step in sorted(steps, key=int):
      self.tree(run / ckpt_lib.CHECKPOINT_DIR / str(step), leave=(ckpt_lib.REPLAY_ITEM,))

  def containers(self, runs) -> None:
    """The named files of every folder from src down to each run (bin/ablate.py's folder of variants)."""
    folders = {self.src}
    for run in runs:
      folders.update(p for p in run.parents if p == self.src or self.src in p.parents)
    for folder in sorted(folders):
      if folder not in runs:
        for n in _CONTAINER_FILES:
          self.file(folder / n)


def _find_runs(src: Path) -> list[Path]:
  """The run folders under `src` (those with a checkpoints/ folder), found without following a symlink."""
  runs = []
  for folder, dirs, _ in os.walk(src):
    folder = Path(folder)
    if ckpt_lib.CHECKPOINT_DIR in dirs and not (folder / ckpt_lib.CHECKPOINT_DIR).is_symlink():
      runs.append(folder)
    dirs[:] = [n for n in dirs if n not in (ckpt_lib.CHECKPOINT_DIR, ckpt_lib.QUARANTINE_DIR)
               and not (folder / n).is_symlink()]
  return sorted(runs)


def pack(agents, workdir: str | os.PathLike, out: str | os.PathLike, all_steps: bool = False,
         params_only: bool = False) -> dict:
  """Copies the training run(s) under `workdir` to `out` without their replay buffers.

  Every run found there (a folder with checkpoints/: one run, or bin/ablate.py's variant
  folders) keeps its logs, configs and summary, and its latest and best checkpoints (every
  one with `all_steps`) without the replay item. Only what this layout names is copied
  (`_RUN_FILES`, final_eval/*.json, each seed's `_SEED_FILES` and `_SEED_TREES`, the kept
  checkpoints, bin/ablate.py's ablate.json): `corrupt_checkpoints/`, the lock and any other
  file stay behind, and a symlink is never followed: it is skipped with a warning and listed
  in "skipped", so no file from outside the workdir lands in a copy meant to be committed. The
  copy is small enough to commit (an LFA seed's train state is about 26 MB; its replay of
  10k to 100k frames is 50 to 500 MB), and training resumes from it with the same command
  and `--workdir out`: LFA's Stage 1 collects its random data again, kept only if it
  matches the saved sha256 (`replay_rebuilt`); LFA's joint stage continues with an empty
  replay that its rollouts refill (`replay_dropped`); sac_stack refuses (`lfa_jax.run.loop`).

  `params_only` packs finished runs for their results alone: no checkpoints/, and each
  seed_<s>/ gets its final params (the latest checkpoint's; no optimiser state, a third of
  the train state) in params/ and params.json (that checkpoint, its env step and the
  params' sha256). Evaluation, plots and reports read the copy as they read the run
  (`load_params`); training cannot resume from it, so a run that is not finished is refused.

  `agents`: the `lfa_jax.agents` package (`load_params` restores the params through it).

  Returns {"runs": [run folders, relative to workdir], "bytes": size of the copy,
  "dropped_bytes": size of what was left out, "skipped": the symlinks left out}.
  """
  src, dest = Path(workdir).absolute(), Path(out).absolute()
  if not src.is_dir():
    raise MissingPathError(f"{workdir} is not a folder; pass a training workdir")
  if dest == src or src in dest.parents:
    raise UsageError(f"--out {out} lies inside {workdir}; pick a folder outside it")
  if dest.exists() and any(dest.iterdir()):
    raise FileExistsError(f"{out} exists and is not empty; pick a new folder or remove it")
  runs = _find_runs(src)
  if not runs:
    raise ckpt_lib.CheckpointError(f"no checkpoints under {workdir}: nothing to resume from")
  if params_only:
    return _pack_params(agents, src, dest, runs)
  keep = {}
  for run in runs:
    checkpointer = ckpt_lib.Checkpointer(run, create=False)
    try:
      steps = checkpointer.all_steps()
      keep[run] = ({str(s) for s in steps} if all_steps else
                   {str(s) for s in (checkpointer.latest_step(), checkpointer.best_step()) if s is not None})
    finally:
      checkpointer.close()
  copy = _NamedCopy(src, dest)
  copy.scan()
  dest.mkdir(parents=True, exist_ok=True)
  copy.containers(runs)
  for run in runs:
    copy.run(run, keep[run])
  return {"runs": [str(r.relative_to(src)) for r in runs], "bytes": dir_bytes(dest),
          "dropped_bytes": max(dir_bytes(src) - copy.bytes, 0), "skipped": copy.skipped}


def _pack_params(agents, src: Path, dest: Path, runs: list) -> dict:
  """pack(params_only=True): every run's logs and configs, and each seed's final params alone."""
  import jax

  latest = {}
  for run in runs:
    checkpointer = ckpt_lib.Checkpointer(run, create=False)
    try:
      step = checkpointer.latest_step()
      host = checkpointer.restore_host(step)
    finally:
      checkpointer.close()
    if host.get("stage") != DONE:
      raise ckpt_lib.CheckpointError(
          f"{run} is not finished (its latest checkpoint {step} is in stage {host.get('stage')!r}, env step "
          f"{host.get('env_steps')}): a params-only copy cannot resume it; pack it without --params_only")
    latest[run] = (step, int(host["env_steps"]))
  copy = _NamedCopy(src, dest)
  copy.scan()
  dest.mkdir(parents=True, exist_ok=True)
  copy.containers(runs)
  for run in runs:
    copy.run(run)
  for run in runs:
    step, env_steps = latest[run]
    out = dest / run.relative_to(src)
    wd = Workdir.open(run)
    for index, seed in enumerate(wd.seeds):
      _, params, source = load_params(agents, wd, index, step)
      params = jax.device_get(params)
      folder = seed_dir(out, seed)
      folder.mkdir(parents=True, exist_ok=True)
      ckpt_lib.save_params(folder / PARAMS_DIR, params)
      ckpt_lib.write_json_atomic(folder / PARAMS_RECORD, {
          "checkpoint_step": int(step), "env_steps": env_steps, "source": source,
          "params_sha256": ckpt_lib.tree_digest(params)})
  return {"runs": [str(r.relative_to(src)) for r in runs], "bytes": dir_bytes(dest),
          "dropped_bytes": max(dir_bytes(src) - copy.bytes, 0), "skipped": copy.skipped}


def merge(agents, sources, dest: str | os.PathLike) -> dict:
  """Joins params-only packs of one config with disjoint seeds into one run folder at `dest`.

  For a comparison whose seeds were trained in pieces (say, two seeds in one session and three
  in the next, each piece a finished run packed with `pack(params_only=True)`): each seed
  trains exactly as it would beside the others, so the pieces together are the run of all
  the seeds. The configs must agree in every field but `seed` (a piece's first seed) and
  `log.machine`. `dest` gets the first piece's config.json, every piece's seed_<s>/ folders,
  seeds.json with the seeds in the pieces' order, and summary.json with the pieces' wall-clock
  added up and `merged_from` (each piece's folder, seeds, wall-clock and starts). The pieces'
  final evaluations (final_eval/, `bin/evaluate.py --all_seeds`) are joined by name
  (`join_final_evals`), so a piece evaluated in the session that trained it need not
  be evaluated again. `agents`: the `lfa_jax.agents` package (the params restore through it).
  Returns the summary.

  Nothing is written until every piece has passed its checks (each seed's params restore and
  match their sha256, configs agree, seeds are disjoint integers); `dest` is then written
  as a temporary folder beside it and renamed into place, so it appears whole or not at all.
  """
  import shutil
  import tempfile

  sources = [Path(src) for src in sources]
  dest = Path(dest)
  if len(sources) < 2:
    raise UsageError(f"merge needs two or more run folders, got {len(sources)}")
  if dest.exists() and any(dest.iterdir()):
    raise FileExistsError(f"{dest} exists and is not empty; pick a new folder or remove it")
  # Every piece is checked in full before anything is written: each seed's params restore and match the sha256
  # in its params.json, the configs agree, the seeds are disjoint.
  seeds, configs, pieces = [], [], []
  for src in sources:
    if not src.is_dir():
      raise MissingPathError(f"{src} does not exist; pass run folders packed with bin/pack.py --params_only")
    if not is_run(src):
      raise ckpt_lib.CheckpointError(f"{src} is not a run folder of this layout (no {SEEDS_FILE})")
    if (src / ckpt_lib.CHECKPOINT_DIR).exists():
      raise ckpt_lib.CheckpointError(f"{src} holds checkpoints: merge params-only packs of finished runs "
                                     f"(bin/pack.py --params_only)")
    pieces.append(Workdir.open(src))
    configs.append(ckpt_lib.config_to_dict(pieces[-1].config))
    for seed in pieces[-1].seeds:
      if seed in seeds:
        raise UsageError(f"seed {seed} is in more than one of {[str(s) for s in sources]}: the pieces must have "
                         f"disjoint seeds")
      seeds.append(seed)
  for src, config in zip(sources[1:], configs[1:]):
    diff = {k: v for k, v in ckpt_lib.config_changes(configs[0], config).items() if k not in ("seed", "log.machine")}
    if diff:
      details = "; ".join(f"{k}: {a!r} in {sources[0]}, {b!r} in {src}" for k, (a, b) in diff.items())
      raise UsageError(f"{src} was trained with another config than {sources[0]} ({details}); merge runs of one config")
  for src, piece in zip(sources, pieces):
    for seed in piece.seeds:
      record = piece.params_record(seed)
      if record is None:
        raise ckpt_lib.CheckpointError(f"{src} has no packed params for seed {seed} "
                                       f"({seed_dir(src, seed) / PARAMS_RECORD}); pack it with --params_only")
      if not piece.params_dir(seed).is_dir():
        raise ckpt_lib.CheckpointError(f"{src} has no params for seed {seed} (no folder {piece.params_dir(seed)}"
                                       f"); pack that run again with --params_only")
      _load_packed_params(agents, piece, seed, None, record)  # restores them and checks their sha256
  summaries = [read_summary(src) or {} for src in sources]
  final_evals = join_final_evals(sources, dest, seeds)
  # Written into a temporary folder beside dest and renamed into place: dest appears whole or not at all.
  dest.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.merging-", dir=dest.parent))
  try:
    shutil.copy(sources[0] / ckpt_lib.CONFIG_FILE, tmp / ckpt_lib.CONFIG_FILE)
    for src, piece in zip(sources, pieces):
      for seed in piece.seeds:
        shutil.copytree(seed_dir(src, seed), seed_dir(tmp, seed), symlinks=True)
    ckpt_lib.write_json_atomic(tmp / SEEDS_FILE, {"seeds": seeds})
    summary = dict(summaries[0], seeds=seeds)
    for key in ("last_eval", "best_eval"):
      summary[key] = {k: v for piece in summaries for k, v in (piece.get(key) or {}).items()}
    walls = [piece.get("wall_s") for piece in summaries]
    summary["wall_s"] = float(sum(walls)) if all(w is not None for w in walls) else None
    summary["starts"] = [start for piece in summaries for start in piece.get("starts", [])]
    summary["merged_from"] = [{"workdir": str(src), "seeds": wd.seeds, "wall_s": piece.get("wall_s"),
                               "starts": piece.get("starts", [])} for src, wd, piece in zip(sources, pieces, summaries)]
    ckpt_lib.write_json_atomic(tmp / SUMMARY_FILE, summary)
    for name, doc in final_evals.items():
      ckpt_lib.write_json_atomic(tmp / FINAL_EVAL_DIR / f"{name}.json", doc)
    if dest.exists():
      dest.rmdir()  # empty (checked above)
    os.rename(tmp, dest)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return summary


# Per-seed final evaluations of a run (bin/evaluate.py --all_seeds): <run>/final_eval/<name>.json, one file a
# policy, episode count and seed set; lfa_jax.run.evaluate writes them.
FINAL_EVAL_DIR = "final_eval"
# The fields of a final evaluation file that say how it was made; two files agreeing in them can be joined.
_FINAL_EVAL_PROTOCOL = ("policy", "episodes", "seed_set", "seed_set_version", "max_steps", "algo", "env")


def protocol_diff(a: dict, b: dict) -> dict:
  """{field: (a's, b's)} for each field of how two final evaluation files were made that differs; {} if none."""
  return {k: (a.get(k), b.get(k)) for k in _FINAL_EVAL_PROTOCOL if a.get(k) != b.get(k)}


def final_eval_doc(head: dict, seeds, results: dict) -> dict:
  """A final evaluation file: `head`, the `results` of those `seeds` that have one (in `seeds`' order), their mean."""
  done = [str(s) for s in seeds if str(s) in results]
  means = [results[s]["mean"] for s in done]
  return dict(head, complete=len(done) == len(seeds),
              checkpoint_steps={s: results[s]["checkpoint_step"] for s in done},
              results={s: results[s] for s in done},
              mean=float(np.mean(means)) if means else None,
              std=float(np.std(means, ddof=1)) if len(means) > 1 else None)


def join_final_evals(sources, dest: Path, seeds) -> dict[str, dict]:
  """The final evaluations of run folders with disjoint seeds, joined for their merge into `dest` (`merge`).

  For each name in any source's final_eval/ (greedy_100_dev, ...), one file's contents holding
  every source's per-seed results under that name, in the order of `seeds` (the merged
  folder's); it is "complete" only when every seed has one. The evaluation is deterministic
  and each seed keeps its params and episode seeds in `dest`, so
  `evaluate.evaluate_all_seeds(agents, dest, ...)` keeps these results and evaluates only the seeds that have none. Files whose protocol
  (policy, episodes, seed set, step cap, algo, env) differs between sources are errors.
  Returns {name: contents}; writes nothing.
  """
  docs: dict[str, list[tuple[Path, dict]]] = {}
  for src in sources:
    for path in sorted((Path(src) / FINAL_EVAL_DIR).glob("*.json")):
      try:
        docs.setdefault(path.stem, []).append((path, json.loads(path.read_text())))
      except json.JSONDecodeError as e:
        raise ckpt_lib.CheckpointError(f"{path} is not valid JSON ({e}); evaluate that piece again or delete it")
  joined = {}
  for name, found in docs.items():
    (first_path, first), results = found[0], {}
    for path, doc in found:
      diff = protocol_diff(first, doc)
      if diff:
        raise UsageError(f"{path} and {first_path} were evaluated differently ({diff}); move one aside and "
                         f"evaluate the merged folder: bin/evaluate.py --workdir {dest} --all_seeds "
                         f"--policy {first.get('policy')} --episodes {first.get('episodes')}")
      results.update(doc.get("results", {}))
    head = {k: v for k, v in first.items() if k not in ("complete", "checkpoint_steps", "results", "mean", "std")}
    head.update(workdir=str(dest), seeds=list(seeds))
    joined[name] = final_eval_doc(head, seeds, results)
  return joined


SPLIT_FROM_FILE = "split_from.json"


def split(agents, src: str | os.PathLike, dest: str | os.PathLike, seeds, step: Optional[int] = None) -> dict:
  """A new workdir at `dest` holding `seeds`, some of the seeds of the run in `src`, at its checkpoint `step`.

  The other half of `merge`: a run whose seeds train in lockstep can go on in pieces that each
  fit a session (say, two of five seeds through LFA's Stage 2 in one session, three in the
  next), since each seed computes the same beside others as alone. `dest` gets that
  checkpoint (default: the latest) cut to `seeds`: their train state, host counters, logs and
  replay (when src has it), under the config of src with its `seed` field set to the first
  of `seeds`, and `split_from.json` (src, step, env step, stage, seeds). The piece's
  wall-clock so far is src's in proportion to its seeds (they trained one after another in
  each lockstep step), so merged pieces add up to the run's. The same training command with
  `--workdir dest` and those seeds resumes it. src is only read. `agents`: the `lfa_jax.agents`
  package (the state to restore into).
  """
  import shutil

  import jax
  import jax.numpy as jnp

  src, dest = Path(src), Path(dest)
  if not is_run(src):
    raise ckpt_lib.CheckpointError(f"{src} is not a training workdir of this layout (no {SEEDS_FILE})")
  wd = Workdir.open(src)
  have = wd.seeds
  seeds = [int(x) for x in seeds]
  if not seeds or len(set(seeds)) != len(seeds) or any(x not in have for x in seeds):
    raise UsageError(f"--seeds must be distinct seeds of {src}, which holds {have}; got {seeds}")
  if ckpt_lib.has_checkpoint(dest) or (dest.exists() and any(dest.iterdir())):
    raise FileExistsError(f"{dest} exists and is not empty; pick a new folder for the split")
  config = wd.config
  single = agents.module(wd.algo).build_state(wd.seed_config(have[0]))
  target = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(have), *a.shape)), single)
  checkpointer = ckpt_lib.Checkpointer(src, create=False)
  try:
    step = checkpointer.latest_step() if step is None else int(step)
    if step is None:
      raise ckpt_lib.CheckpointError(f"no checkpoints in {checkpointer.directory}: nothing to split")
    state, host, replay = checkpointer.restore(target, step, with_replay=True)
  finally:
    checkpointer.close()
  index = np.array([have.index(x) for x in seeds])
  pick = lambda rows: [rows[i] for i in index]
  state = jax.tree_util.tree_map(lambda a: np.asarray(a)[index], jax.device_get(state))
  # The seeds trained one after another in each lockstep step (seed_exec loop on a CPU), so the
  # piece's share of the wall-clock so far is in proportion to its seeds: pieces merged again add up.
  host = dict(host, seeds=seeds, per_seed=pick(host["per_seed"]),
              wall_s=float(host.get("wall_s", 0.0)) * len(seeds) / len(have))
  if "agent" in host and "per_seed" in host["agent"]:
    host["agent"] = dict(host["agent"], per_seed=pick(host["agent"]["per_seed"]))
  if replay is not None:
    replay = {f"seed_{x}": replay[f"seed_{x}"] for x in seeds}
  new_config = seeds_lib.seed_config(config, seeds[0])
  dest.mkdir(parents=True, exist_ok=True)
  ckpt_lib.write_config(dest, new_config)
  ckpt_lib.write_json_atomic(dest / SEEDS_FILE, {"seeds": seeds})
  for x in seeds:
    shutil.copytree(seed_dir(src, x), seed_dir(dest, x), ignore=shutil.ignore_patterns(PARAMS_DIR, PARAMS_RECORD))
  out = ckpt_lib.Checkpointer(dest)
  try:
    out.save(step, state, host, replay)
  finally:
    out.close()
  record = {"workdir": str(src.absolute()), "step": step, "env_steps": int(host["env_steps"]),
            "stage": host.get("stage"), "seeds": seeds, "from_seeds": have, "wall_s": host["wall_s"],
            "from_wall_s": host["wall_s"] * len(have) / len(seeds)}
  ckpt_lib.write_json_atomic(dest / SPLIT_FROM_FILE, record)
  return record


# ----------------------------------------------------------------------------- starting a run from another's checkpoint

FORKED_FROM_FILE = "forked_from.json"


def fork(src: str | os.PathLike, dest: str | os.PathLike, config, step: Optional[int] = None) -> dict:
  """Makes `dest` a new workdir that resumes from checkpoint `step` (default: the latest) of the run in `src`.

  For variants that share what comes before that checkpoint (say, Stage 2 settings after one
  Stage 1): `config` may differ from src's in any field that leaves the train state's
  shapes as they are (a field that changes them fails at the restore, naming the checkpoint).
  `dest` gets that checkpoint (replay included), seeds.json, each seed's log up to it (the
  loop cuts the log back to the checkpoint), and `forked_from.json`: src, step, env step and
  the changed fields. src is only read. Returns that record; called again for the same src
  (and step) on a `dest` it made, it copies nothing and returns the record, so the same
  command resumes the new run.
  """
  import shutil

  src, dest = Path(src), Path(dest)
  if not is_run(src):
    raise ckpt_lib.CheckpointError(f"{src} is not a training workdir of this layout (no {SEEDS_FILE}); "
                                   f"pass the workdir of the run to start from")
  if (dest / FORKED_FROM_FILE).exists():  # started already: the same command resumes it
    record = json.loads((dest / FORKED_FROM_FILE).read_text())
    if record["workdir"] == str(src.absolute()) and (step is None or int(step) == record["step"]):
      return record
    raise ckpt_lib.CheckpointError(f"{dest} was started from checkpoint {record['step']} of {record['workdir']}, "
                                   f"not from {src}" + ("" if step is None else f" checkpoint {step}")
                                   + "; pick a new --workdir")
  if ckpt_lib.has_checkpoint(dest):
    raise ckpt_lib.CheckpointError(f"{dest} already holds a run; pick a new --workdir to start from {src}")
  checkpointer = ckpt_lib.Checkpointer(src, create=False)
  try:
    step = checkpointer.latest_step() if step is None else int(step)
    if step is None:
      raise ckpt_lib.CheckpointError(f"no checkpoints in {checkpointer.directory}: nothing to start from")
    host = checkpointer.restore_host(step)  # names the checkpoints there if `step` is not one of them
  finally:
    checkpointer.close()
  wd = Workdir.open(src)
  ckpt_lib.check_algo(host, config.algo, src)
  changes = ckpt_lib.config_changes(ckpt_lib.config_to_dict(wd.config), config)
  changes.pop("log.machine", None)  # where each run started: informational
  record = {"workdir": str(src.absolute()), "step": step, "env_steps": int(host["env_steps"]),
            "stage": host.get("stage"), "changes": {k: {"from": a, "to": b} for k, (a, b) in changes.items()}}
  shutil.copytree(src / ckpt_lib.CHECKPOINT_DIR / str(step), dest / ckpt_lib.CHECKPOINT_DIR / str(step))
  shutil.copy(src / SEEDS_FILE, dest / SEEDS_FILE)
  for seed in wd.seeds:
    log_file = wd.metrics_path(seed)
    if log_file.exists():
      seed_dir(dest, seed).mkdir(parents=True, exist_ok=True)
      shutil.copy(log_file, seed_dir(dest, seed) / metrics_lib.METRICS_FILE)
  ckpt_lib.write_json_atomic(dest / FORKED_FROM_FILE, record)
  return record
