"""Every bin/ script parses its flags: `--help` exits 0 and lists them (run in parallel: each imports jax)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "bin").glob("*.py"))
# Scripts whose --config is lfa_jax.cli.define_config_flag: it must show in their own --help.
CONFIG_SCRIPTS = {"ablate", "bench_learner", "bench_seeds", "plan", "rep_levers", "train"}


def test_every_script_answers_help_with_exit_0():
  assert len(SCRIPTS) >= 14
  nice = ["nice", "-n", "15"] if os.name == "posix" else []
  procs = {s.stem: subprocess.Popen([*nice, sys.executable, str(s), "--help"], cwd=ROOT, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True) for s in SCRIPTS}
  results = {name: (p.wait(timeout=300), *p.communicate()) for name, p in procs.items()}
  for name, (rc, out, err) in results.items():
    assert rc == 0, f"bin/{name}.py --help: exit {rc}\n{err[-2000:]}"
    assert f"bin/{name}.py:" in out, f"bin/{name}.py --help lists no flags of its own:\n{out[-2000:]}"
    if name in CONFIG_SCRIPTS:
      assert "--config:" in out, f"bin/{name}.py --help does not list --config:\n{out[-2000:]}"
