"""What the bin/ scripts share: a mistake the user can fix is one `error: ...` line on stderr and exit status 2.

`run(main)` is `absl.app.run(main)` with two additions:

* flag parsing errors, a config override naming a key the config does not have
  (`--config.train.nonexistent=1`) among them, become one line instead of chained tracebacks;
* `USER_ERRORS` raised by `main` (a bad config value, an unusable workdir or checkpoint,
  a missing file) become one line too. Anything else is a bug and keeps its traceback.

Either way the process exits 2, without orbax's "Event loop is closed" noise: not at shutdown,
and not from its background threads when a restore fails (`quiet_unraisable`).
Set LFA_TRACEBACK=1 to get the full traceback of an error from `main` instead. `--help` exits 0.

Flags are absl's. `define_config_flag` is the one definition of `--config` (the experiment
config, with its `--config.key=value` overrides) for every script that takes one; the flag
belongs to the script that calls it, so its `--help` lists it. `int_list` reads a
comma-separated integer flag, `call` is `run`'s error handling for a function called in-process.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Optional

from absl import app, flags
from ml_collections import config_flags

from lfa_jax import presets
from lfa_jax.run.checkpoint import CheckpointError

# Flags defined by the functions below are attributed to their caller (the script), not to this module.
flags.disclaim_key_flags()

EXIT_USAGE = 2
# Exceptions whose message says what the user got wrong and how to fix it.
USER_ERRORS = (CheckpointError, ValueError, KeyError, TypeError, FileNotFoundError, NotADirectoryError,
               PermissionError, NotImplementedError)


# The experiment of the scripts whose --config is optional (plan, rep_levers, bench_learner, bench_seeds).
DEFAULT_CONFIG = "configs/experiment.py:takecover,cpu"
HELP_FLAGS = ("help", "helpshort", "helpfull", "helpxml", "?")


def define_config_flag(required: bool = True, help_string: Optional[str] = None,
                       lock_config: bool = True) -> flags.FlagHolder:
  """The `--config` flag: an experiment config, with `--config.key=value` overrides; `.value` is the ConfigDict.

  Every script that takes an experiment config defines it through this function, so what
  `--config` accepts is decided here: what `lfa_jax.presets.config_flag` takes (preset specs,
  config files with an optional `:arg`, old config names; see `lfa_jax.presets.load_config_file`).
  Required by default; otherwise it defaults to DEFAULT_CONFIG. `config_file()` is the text given.
  """
  holder = presets.config_flag("config", None if required else DEFAULT_CONFIG, lock_config=lock_config,
                                  **({"help_string": help_string} if help_string else {}))
  flags.declare_key_flag("config")  # listed in the calling script's --help
  if required:
    flags.mark_flag_as_required("config")
  return holder


def config_file() -> str:
  """The config file `--config` named (the default's when it was not given)."""
  return config_flags.get_config_filename(flags.FLAGS["config"])


def int_list(holder: flags.FlagHolder):
  """The values of a comma-separated list flag as ints, None when it was not given; ValueError names the flag."""
  if holder.value is None:
    return None
  try:
    return [int(s) for s in holder.value]
  except ValueError:
    raise ValueError(f"--{holder.name} must be comma-separated integers, got {','.join(holder.value)!r}") from None


def message(e: BaseException) -> str:
  """The one-line text of an exception (a KeyError's without the quotes str() adds)."""
  text = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
  return " ".join(text.split()) or type(e).__name__


def fail(text: str) -> int:
  """Prints `error: text` to stderr; returns the exit status for it."""
  print(f"error: {text}", file=sys.stderr, flush=True)
  return EXIT_USAGE


def _override_message(e: BaseException, argv) -> str:
  key = message(e).strip("\"'")
  overrides = [a for a in argv[1:] if a.startswith("--config.")]
  culprit = next((a for a in overrides if key and key in a.split("=")[0].split(".")), None)
  where = f" in {culprit.split('=')[0]}" if culprit else ""
  return (f"unknown config key {key!r}{where}: the config has no such field. "
          f"Check the spelling against lfa_jax/config.py default_config()")


def _asks_help(argv) -> bool:
  return any(a.lstrip("-").split("=")[0] in HELP_FLAGS for a in argv[1:] if a.startswith("-"))


def parse_flags(argv):
  """absl's flag parsing, with its errors as one line and exit status 2; --help exits 0 (absl's exits 1)."""
  try:
    return flags.FLAGS(argv)
  except SystemExit as e:
    if e.code == 1 and _asks_help(argv):
      sys.exit(0)
    raise
  except flags.Error as e:
    sys.exit(fail(f"{message(e)}. Pass --help for the flags"))
  except (AttributeError, KeyError) as e:  # ml_collections: an override of a key the config lacks
    sys.exit(fail(_override_message(e, argv)))
  except USER_ERRORS as e:  # the config file itself failed
    sys.exit(fail(message(e)))


def quiet_exit(status: int) -> None:
  """Exits now: no interpreter teardown, so orbax's background event loop cannot print after an error."""
  sys.stdout.flush()
  sys.stderr.flush()
  logging.shutdown()
  os._exit(status)


def _is_closed_loop_noise(exc: Optional[BaseException]) -> bool:
  return isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"


def quiet_unraisable(hook=None):
  """A `sys.unraisablehook` that drops asyncio's "Event loop is closed" and hands the rest to `hook`.

  When orbax fails to restore a corrupt checkpoint, a callback of its I/O threads can still
  fire on the event loop the failed restore has closed; Python then prints that RuntimeError
  as an "exception ignored" traceback beside the one-line error, at a moment that depends on
  the threads' timing. It says nothing about the user's mistake, so the scripts drop it.
  """
  hook = hook or sys.__unraisablehook__

  def filtered(unraisable) -> None:
    if not _is_closed_loop_noise(getattr(unraisable, "exc_value", None)):
      hook(unraisable)
  return filtered


def call(fn, *args, user_errors=(), **kwargs):
  """`fn(*args, **kwargs)`'s exit status: what it returns or, for one of USER_ERRORS (or `user_errors`) it
  raises, EXIT_USAGE after its `error: ...` line (LFA_TRACEBACK=1: raised instead)."""
  try:
    return fn(*args, **kwargs)
  except USER_ERRORS + tuple(user_errors) as e:
    if os.environ.get("LFA_TRACEBACK", "0") == "1":
      raise
    return fail(message(e))


def run(main, user_errors=()) -> None:
  """`app.run(main)` with one-line errors (module docstring); `user_errors`: more exception types to treat so."""
  sys.unraisablehook = quiet_unraisable(sys.unraisablehook)

  def wrapped(argv):
    status = call(main, argv, user_errors=user_errors)
    if status == EXIT_USAGE:
      quiet_exit(status)
    return status
  app.run(wrapped, flags_parser=parse_flags)
