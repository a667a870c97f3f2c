"""What the bin/ scripts share: a mistake the user can fix is one `error: ...` line on stderr and exit status 2.

`run(main)` is `absl.app.run(main)` with two additions:

* flag parsing errors, a config override naming a key the config does not have
  (`--config.train.nonexistent=1`) among them, become one line instead of chained tracebacks;
* `USER_ERRORS` raised by `main` (a bad config value, an unusable workdir or checkpoint,
  a missing file) become one line too. Anything else is a bug and keeps its traceback.

Either way the process exits 2, without orbax's "Event loop is closed" noise at shutdown.
Set LFA_TRACEBACK=1 to get the full traceback of an error from `main` instead.
"""

from __future__ import annotations

import logging
import os
import sys

from absl import app, flags

from lfa_jax.checkpoint import CheckpointError

EXIT_USAGE = 2
# Exceptions whose message says what the user got wrong and how to fix it.
USER_ERRORS = (CheckpointError, ValueError, KeyError, TypeError, FileNotFoundError, NotADirectoryError,
               PermissionError, NotImplementedError)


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


def parse_flags(argv):
  """absl's flag parsing, with its errors as one line and exit status 2."""
  try:
    return flags.FLAGS(argv)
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


def run(main) -> None:
  """`app.run(main)` with one-line errors (module docstring)."""
  def wrapped(argv):
    try:
      status = main(argv)
    except USER_ERRORS as e:
      if os.environ.get("LFA_TRACEBACK", "0") == "1":
        raise
      status = fail(message(e))
    if status == EXIT_USAGE:
      quiet_exit(status)
    return status
  app.run(wrapped, flags_parser=parse_flags)
