"""The package's import graph has no cycle and no private name used across modules (scripts/import_graph.py)."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_the_package_imports_have_no_cycle_and_no_private_names_across_modules():
  done = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py")], capture_output=True, text=True,
                        timeout=120)
  report = [line for line in done.stdout.splitlines() if line.startswith(("cycle", "private")) or "modules;" in line]
  assert done.returncode == 0, "\n".join(report) or done.stderr[-2000:]
  assert "cycles: 0; cross-module private names: 0" in done.stdout
