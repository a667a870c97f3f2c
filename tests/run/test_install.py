"""A non-editable install (`pip install .`) works on its own: outside the checkout, with no configs/ folder.

The package is built from a copy of the checkout and installed with `pip install --no-deps
--target <tmp>/site`; a child Python with PYTHONPATH=<tmp>/site, started in an empty folder,
imports it from there, loads presets (a spec, an old config path, configs/experiment.py:<spec>)
and trains the smoke preset for one Stage 2 rollout through the training loop (`lfa_jax.run.loop`).
Build isolation is kept off when the running interpreter can build a wheel itself (setuptools
with bdist_wheel), so no network is needed then; otherwise pip fetches setuptools and wheel from
the package index, as `pip install .` does.
"""

import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# What a build of the package does not need; the copy leaves them out (results/ alone is tens of MB).
NOT_COPIED = (".git", ".venv", "venv", "runs", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache",
              "results", "tests", "_vizdoom")


def _builds_a_wheel_offline() -> bool:
  """setuptools >= 61 (setup.cfg's build requirement) that has bdist_wheel: its own (>= 70.1) or wheel's."""
  try:
    version = tuple(int(x) for x in importlib.metadata.version("setuptools").split(".")[:2])
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return False
  return version >= (61, 0) and (version >= (70, 1) or importlib.util.find_spec("wheel") is not None)


CHILD = textwrap.dedent("""
    import json, pathlib, sys
    import lfa_jax
    from lfa_jax import agents, config, presets
    from lfa_jax.run import loop

    out = {"file": lfa_jax.__file__, "loop": loop.__file__}
    spec = presets.load_config_file("takecover,cpu,ppo_stack")
    file = presets.load_config_file("configs/experiment.py:takecover,cpu,ppo_stack")  # no such file here: the preset
    assert spec.to_dict() == file.to_dict() == presets.get_config("takecover,ppo_stack,cpu").to_dict()
    c = presets.load_config_file("configs/experiment.py:smoke")
    assert c.to_dict() == presets.get_config("smoke").to_dict()
    with c.unlocked():  # smaller still: Stage 1, one Stage 2 rollout with a representation update, an evaluation
      c.net.channels, c.net.hidden = (8, 16), 32
      c.train.num_envs, c.train.rollout_len, c.train.ppo_epochs = 2, 32, 1
      c.train.pretrain_steps, c.train.pretrain_epochs, c.train.total_steps = 64, 1, 128
      c.train.rep_batch = c.train.policy_batch = c.train.minibatch = c.train.rep_every = 32
      c.eval.every, c.eval.episodes, c.eval.health_frames = 128, 1, 0
      c.log.checkpoint_every = 128
    summary = loop.train(agents.make_agent, config.validate(c), sys.argv[1], progress=False)
    out["env_steps"] = int(summary["env_steps"])
    print("RESULT " + json.dumps(out))
""")


@pytest.mark.slow
def test_a_non_editable_install_trains_a_preset_outside_the_checkout(tmp_path):
  src, site, elsewhere = tmp_path / "src", tmp_path / "site", tmp_path / "elsewhere"
  shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_COPIED))
  cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-input", "--disable-pip-version-check",
         "--quiet", "--target", str(site), str(src)]
  if _builds_a_wheel_offline():
    cmd.insert(4, "--no-build-isolation")
  r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

  # Every module of the checkout was installed: a folder under lfa_jax/ without an __init__.py is no
  # package to setup.cfg's `packages = find:`, and a non-editable install would leave it out.
  modules = sorted(p.relative_to(src) for p in (src / "lfa_jax").rglob("*.py"))
  missing = [str(m) for m in modules if not (site / m).exists()]
  assert not missing, f"not installed (does each folder have an __init__.py?): {missing}"
  assert not (site / "configs").exists()

  elsewhere.mkdir()
  env = dict(os.environ, PYTHONPATH=str(site))
  r = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "run")], capture_output=True, text=True,
                     timeout=600, cwd=elsewhere, env=env)
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  out = json.loads(next(line for line in r.stdout.splitlines() if line.startswith("RESULT "))[len("RESULT "):])
  for key in ("file", "loop"):
    assert Path(out[key]).resolve().is_relative_to(site.resolve()), out
  assert out["env_steps"] >= 128
  # The one workdir layout (`lfa_jax.run.layout`): the smoke preset's seed 0 logs under seed_0/.
  from lfa_jax.run import layout
  assert layout.metrics_path(tmp_path / "run") == tmp_path / "run" / "seed_0" / "metrics.jsonl"
  assert layout.metrics_path(tmp_path / "run").exists()
