"""The package's import graph (scripts/import_graph.py, importlib imports included) has no cycle, no import
from lfa_jax.run of lfa_jax.agents, and no private name used across modules."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_the_package_imports_have_no_cycle_no_layer_violation_and_no_private_names_across_modules():
  done = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py")], capture_output=True, text=True,
                        timeout=120)
  report = [line for line in done.stdout.splitlines()
            if line.startswith(("cycle", "private", "layer")) or "modules;" in line]
  assert done.returncode == 0, "\n".join(report) or done.stderr[-2000:]
  assert "cycles: 0; cross-module private names: 0; layer violations: 0" in done.stdout


def _graph_of(root: pathlib.Path, files: dict) -> subprocess.CompletedProcess:
  """scripts/import_graph.py run on a package `lfa_jax` of `files` ({relative path: source}) under `root`."""
  for rel, text in {"lfa_jax/__init__.py": "", "lfa_jax/run/__init__.py": "", "lfa_jax/agents/__init__.py": "",
                    **files}.items():
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    (root / rel).write_text(text)
  return subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py"), str(root)], capture_output=True,
                        text=True, timeout=120)


def test_an_importlib_f_string_import_is_an_edge_to_every_module_under_its_prefix(tmp_path):
  # The shape of the cycle that once hid behind importlib: run/loop loads an agent module by name,
  # and that agent module imports run/loop.
  done = _graph_of(tmp_path, {
      "lfa_jax/run/loop.py": "import importlib\n\n\ndef make(algo):\n"
                             "  return importlib.import_module(f'lfa_jax.agents.{algo}')\n",
      "lfa_jax/agents/lfa.py": "from lfa_jax.run import loop\n",
      "lfa_jax/agents/sac.py": "",
  })
  assert done.returncode == 1, done.stdout
  assert "lfa_jax.run.loop: lfa_jax.agents.lfa, lfa_jax.agents.sac" in done.stdout
  cycles = [line.split(": ", 1)[1].split(" -> ") for line in done.stdout.splitlines() if line.startswith("cycle:")]
  assert "cycles: 1;" in done.stdout and len(cycles) == 1 and cycles[0][0] == cycles[0][-1], done.stdout
  assert set(cycles[0]) == {"lfa_jax.run.loop", "lfa_jax.agents.lfa"}
  assert "layer: lfa_jax.run.loop -> lfa_jax.agents.lfa" in done.stdout
  assert "layer: lfa_jax.run.loop -> lfa_jax.agents.sac" in done.stdout


def test_run_importing_agents_is_a_layer_violation_and_agents_importing_run_is_not(tmp_path):
  down = _graph_of(tmp_path / "down", {
      "lfa_jax/run/evaluate.py": "def load():\n  from lfa_jax.agents import lfa\n  return lfa\n",
      "lfa_jax/agents/lfa.py": "",
  })
  assert down.returncode == 1 and "cycles: 0;" in down.stdout and "layer violations: 1" in down.stdout, down.stdout
  assert "layer: lfa_jax.run.evaluate -> lfa_jax.agents.lfa" in down.stdout
  up = _graph_of(tmp_path / "up", {
      "lfa_jax/run/evaluate.py": "",
      "lfa_jax/agents/lfa.py": "import importlib\nfrom lfa_jax.run import evaluate\n"
                               "LOOP = importlib.import_module('lfa_jax.run.evaluate')\n",
  })
  assert up.returncode == 0, up.stdout
  assert "lfa_jax.agents.lfa: lfa_jax.run.evaluate" in up.stdout and "layer violations: 0" in up.stdout


def test_the_algorithms_import_no_analysis_and_the_shared_pieces_no_algorithm(tmp_path):
  done = _graph_of(tmp_path, {
      "lfa_jax/analysis/__init__.py": "", "lfa_jax/rl/__init__.py": "", "lfa_jax/nets/__init__.py": "",
      "lfa_jax/analysis/health.py": "",
      "lfa_jax/analysis/diagnose.py": "from lfa_jax.agents import lfa\n",
      "lfa_jax/agents/lfa.py": "from lfa_jax.analysis import health\nfrom lfa_jax.rl import ppo\n",
      "lfa_jax/rl/ppo.py": "from lfa_jax.nets import networks\n",
      "lfa_jax/rl/losses.py": "from lfa_jax.agents import lfa\n",
      "lfa_jax/nets/networks.py": "",
  })
  assert done.returncode == 1 and "cycles: 0;" in done.stdout and "layer violations: 2" in done.stdout, done.stdout
  assert "layer: lfa_jax.agents.lfa -> lfa_jax.analysis.health" in done.stdout
  assert "layer: lfa_jax.rl.losses -> lfa_jax.agents.lfa" in done.stdout
