"""The scripts' error handling (`lfa_jax.cli`): one line for a user's mistake, no asyncio noise beside it."""

import subprocess
import sys
import textwrap
import types

from lfa_jax import cli


def test_quiet_unraisable_drops_only_the_closed_event_loop():
  seen = []
  hook = cli.quiet_unraisable(seen.append)
  noise = types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed"), object=None)
  other = types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed, and more"), object=None)
  bug = types.SimpleNamespace(exc_value=KeyError("x"), object=None)
  for unraisable in (noise, other, bug):
    hook(unraisable)
  assert seen == [other, bug]


def test_a_script_prints_its_error_line_without_the_noise_but_with_other_unraisables(tmp_path):
  # An object whose __del__ raises reaches sys.unraisablehook, as orbax's callbacks on a closed loop do.
  script = tmp_path / "script.py"
  script.write_text(textwrap.dedent("""
      from lfa_jax import cli

      class Raises:
        def __init__(self, text):
          self.text = text

        def __del__(self):
          raise RuntimeError(self.text)

      def main(argv):
        Raises("Event loop is closed")
        Raises("a real bug in a destructor")
        raise ValueError("--thing must be positive, got -1")

      cli.run(main)
  """))
  done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
  assert done.returncode == cli.EXIT_USAGE
  assert "error: --thing must be positive, got -1" in done.stderr
  assert "a real bug in a destructor" in done.stderr
  assert "Event loop is closed" not in done.stderr
