"""lfa_jax.presets and its load_config_file: presets, config files, and what neither is."""

import re
import sys
from pathlib import Path

import pytest
from absl import flags

from lfa_jax import config as config_lib
from lfa_jax import presets

ROOT = Path(__file__).resolve().parents[1]


def test_a_config_file_loads_with_and_without_its_argument(tmp_path, monkeypatch):
  monkeypatch.chdir(ROOT)
  assert presets.load_config_file("configs/experiment.py").to_dict() == presets.get_config("takecover").to_dict()
  assert (presets.load_config_file("configs/experiment.py:takecover,cpu,ppo_stack").to_dict()
          == presets.get_config("takecover,cpu,ppo_stack").to_dict())
  monkeypatch.chdir(tmp_path)  # outside the checkout: configs/experiment.py is not there, the preset is
  assert presets.load_config_file("configs/experiment.py:smoke,sac_stack").to_dict() == \
      presets.get_config("smoke,sac_stack").to_dict()
  mine = tmp_path / "mine.py"
  mine.write_text("from lfa_jax import presets\n\n\ndef get_config(spec='carracing,cpu'):\n"
                  "  c = presets.get_config(spec)\n  c.train.num_envs = 4\n  return c\n")
  c = presets.load_config_file(str(mine))
  assert (c.env_name, c.train.num_envs, c.train.total_steps) == ("carracing", 4, 200_000)
  assert presets.load_config_file(f"{mine}:takecover,sac_stack").algo == "sac_stack"
  (tmp_path / "configs").mkdir()
  (tmp_path / "configs" / "bad.py").write_text("def get_config():\n  c = __import__('lfa_jax.presets').presets"
                                                ".get_config('smoke')\n  c.train.total_stepz = 1\n  return c\n")
  with pytest.raises(KeyError, match="unknown config key 'train.total_stepz'"):
    presets.load_config_file(str(tmp_path / "configs" / "bad.py"))


@pytest.mark.parametrize("name", ["takecover_cpu", "configs/takecover_cpu.py", "smoke_ppo_stack",
                                  "configs/takecover_ppo_stack_cpu.py", "experiment"])
def test_old_config_file_names_are_refused_in_one_line(name, monkeypatch):
  """The config files' names before the presets (blocks joined by '_') are not configs any more."""
  monkeypatch.chdir(ROOT)
  with pytest.raises(presets.ConfigNotFoundError) as e:
    presets.load_config_file(name)
  message = str(e.value)
  assert "\n" not in message and presets.known_blocks() in message
  assert name in message


def test_every_environment_runs_every_algorithm_and_budget():
  for env in presets.names("environment"):
    for algo in presets.names("algorithm"):
      for budget in ([""] if env == "smoke" else ["", ",cpu"]):
        c = presets.get_config(f"{env},{algo}{budget}")
        assert c.algo == algo and c.env.frame_stack == (1 if algo == "lfa" else 4)
        if budget:
          assert c.train.total_steps == 200_000 and c.net.compute_dtype == "auto"
        if algo != "lfa":
          assert (c.train.pretrain_steps, c.train.pretrain_epochs, c.variant) == (0, 0, "joint")
          # The baseline is baseline_config of the LFA preset: same env, budget and evaluation.
          lfa = presets.get_config(f"{env}{budget}")
          if env != "smoke":
            assert c.to_dict() == config_lib.baseline_config(lfa, algo).to_dict()
  dl = presets.get_config("defendline,cpu,sac_stack")
  assert (dl.env_name, dl.algo, dl.sac.update_every, dl.sac.batch) == ("defendline", "sac_stack", 8, 128)
  assert presets.get_config("defendline,ppo_stack").train.total_steps == 1_000_000


@pytest.mark.parametrize("variant", config_lib.VARIANTS)
def test_variant_blocks_set_the_variant_and_nothing_else(variant):
  for env in ("smoke", "takecover,cpu"):
    c = presets.get_config(f"{env},{variant}")
    base = presets.get_config(env)
    assert c.variant == variant
    with base.unlocked():
      base.variant = variant
    assert c.to_dict() == base.to_dict()
  assert set(presets.names("variant")) == set(config_lib.VARIANTS)
  assert set(presets.names("algorithm")) == set(config_lib.ALGOS)


@pytest.mark.parametrize("spec, message", [
    ("takecover,dreamer", r"unknown preset block\(s\) 'dreamer' in 'takecover,dreamer'; known blocks: environment "
                          r"\(exactly one\): takecover, carracing, defendline, smoke; budget"),
    ("takecover_cpu", r"unknown preset block\(s\) 'takecover_cpu' in 'takecover_cpu'; known blocks"),
    ("cpu,ppo_stack", "names no environment; add exactly one of: takecover, carracing, defendline, smoke"),
    ("takecover,defendline", r"names 2 environment blocks \(takecover, defendline\); a preset has exactly one of"),
    ("takecover,ppo_stack,sac_stack", "names 2 algorithm blocks"),
    ("takecover,cpu,cpu", "names 2 budget blocks"),
    ("takecover,nodp,fixedrep", "names 2 variant blocks"),
    ("takecover,sac_stack,rnn_pred", "rnn_pred is an LFA variant, and sac_stack is a frame-stack baseline"),
    ("smoke,cpu", "smoke is already sized for a CPU"),
    ("", "empty block name"),
    ("takecover,,cpu", "empty block name"),
])
def test_bad_specs_say_what_is_wrong(spec, message):
  with pytest.raises(presets.PresetError, match=message):
    presets.get_config(spec)
  if spec != "takecover_cpu":  # one unknown name alone: load_config_file's own message (the test above)
    with pytest.raises(ValueError, match=message):
      presets.load_config_file(spec)


def test_unknown_names_and_paths_list_the_presets(tmp_path):
  for name in ("no_such_config", "takecover_dreamer", f"{tmp_path}/configs/no_such.py", "mine.py",
               "configs/takecover_cpu.py:x", "takecover:cpu"):
    with pytest.raises(presets.ConfigNotFoundError) as e:
      presets.load_config_file(name)
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ValueError)
    assert "known configs" in str(e.value) or "takes a ':'" in str(e.value)
    if "known configs" in str(e.value):
      assert presets.known_blocks() in str(e.value)
  with pytest.raises(presets.ConfigNotFoundError, match="unknown preset block.*'foo'"):
    presets.load_config_file("smoke,foo")


def test_config_flag_takes_every_form_and_overrides(monkeypatch, tmp_path):
  monkeypatch.chdir(ROOT)
  for form, spec in (("takecover,cpu,ppo_stack", "takecover,cpu,ppo_stack"),
                     ("configs/experiment.py:smoke,sac_stack", "smoke,sac_stack"), ("smoke", "smoke")):
    fv = flags.FlagValues()
    holder = presets.config_flag("config", flag_values=fv)
    argv = ["prog", f"--config={form}", "--config.seed=7", "--config.train.num_envs=2"]
    monkeypatch.setattr(sys, "argv", argv)
    fv(argv)
    c = holder.value
    assert (c.seed, c.train.num_envs) == (7, 2)
    want = presets.get_config(spec)
    with c.unlocked():
      c.seed, c.train.num_envs = want.seed, want.train.num_envs
    assert c.to_dict() == want.to_dict()
    with pytest.raises(AttributeError):  # locked, as config_flags' configs are
      c.train.total_stepz = 1
  fv = flags.FlagValues()
  holder = presets.config_flag("cfg", default="smoke", flag_values=fv)
  monkeypatch.setattr(sys, "argv", ["prog"])
  fv(["prog"])
  assert holder.value.to_dict() == presets.get_config("smoke").to_dict()
  for bad, message in (("takecover,dreamer", "unknown preset block"), ("configs/takecover_cpu.py", "does not exist")):
    fv = flags.FlagValues()
    presets.config_flag("config", flag_values=fv)
    monkeypatch.setattr(sys, "argv", ["prog", f"--config={bad}"])
    with pytest.raises(flags.IllegalFlagValueError, match=message):
      fv(["prog", f"--config={bad}"])


def _config_args(text: str):
  # Inline code at the end of a sentence ("...:takecover,cpu`.") leaves punctuation after the closing backtick.
  return [a.strip("\"'`").rstrip(".,;:)").strip("\"'`") for a in re.findall(r"--config[= ]+(\S+)", text)
          if not a.startswith(".")]


def test_every_documented_config_loads(monkeypatch):
  """Each `--config X` in the README, results/*/README.md, docs/ and scripts/ still loads (from the checkout)."""
  monkeypatch.chdir(ROOT)
  files = [ROOT / "README.md", *sorted(ROOT.glob("results/*/README.md")), *sorted(ROOT.glob("docs/*.md")),
           *sorted(ROOT.glob("scripts/*"))]
  seen = set()
  for f in files:
    if not f.is_file():  # e.g. a local scripts/__pycache__
      continue
    for arg in _config_args(f.read_text()):
      if "$" in arg or "<" in arg or arg == "instead":
        continue
      seen.add(arg)
      presets.load_config_file(arg)
  assert "configs/experiment.py:takecover,cpu" in seen


def test_net_conv_impl_takes_the_impls_of_nets():
  from lfa_jax.nets import layers
  assert config_lib.CONV_IMPLS == tuple(layers.IMPLS)
  assert config_lib.SEED_EXECS == ("vmap", "map", "loop")


def test_a_saved_config_holds_every_key_and_no_other():
  """`from_saved` fills in nothing: a saved config of another version is refused in one line naming its keys."""
  import json
  saved = json.loads(json.dumps(presets.get_config("smoke").to_dict(), default=list))
  back = config_lib.from_saved(saved, "x/config.json")
  assert back.to_dict() == presets.get_config("smoke").to_dict() and back.net.channels == (16, 32, 32)
  del saved["net"]["input_norm"], saved["train"]["max_nonfinite_steps"]
  saved["loss"]["old"] = 1
  with pytest.raises(config_lib.ConfigKeyError) as e:
    config_lib.from_saved(saved, "x/config.json")
  message = e.value.args[0]
  assert "\n" not in message and message.startswith("x/config.json is not a config of this version")
  assert "it lacks net.input_norm, train.max_nonfinite_steps; it has unknown key(s) loss.old" in message
  saved["net"]["input_norm"], saved["train"]["max_nonfinite_steps"] = "bad", 20
  del saved["loss"]["old"]
  with pytest.raises(config_lib.ConfigError, match="net.input_norm must be one of"):
    config_lib.from_saved(saved)
