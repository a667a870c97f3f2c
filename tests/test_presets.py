"""lfa_jax.presets and its load_config_file: the presets are the old config files, field for field.

tests/fixtures/legacy_configs.json holds `to_dict()` of every configs/*.py file as it was before the
presets replaced them (loaded from those files, with `default_config()` of the same commit).
"""

import json
import re
import sys
from pathlib import Path

import pytest
from absl import flags

from lfa_jax import config as config_lib
from lfa_jax import presets

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = json.loads((Path(__file__).parent / "fixtures" / "legacy_configs.json").read_text())
OLD = FIXTURE["configs"]

# Every old file, with the specs that must give its config (every order of the blocks).
SPECS = {
    "takecover": ["takecover", "takecover,lfa", "takecover,joint", "takecover,lfa,joint"],
    "carracing": ["carracing"],
    "defendline": ["defendline"],
    "smoke": ["smoke", "smoke,lfa"],
    "takecover_cpu": ["takecover,cpu", "cpu,takecover"],
    "carracing_cpu": ["carracing,cpu"],
    "defendline_cpu": ["defendline,cpu"],
    "takecover_ppo_stack": ["takecover,ppo_stack", "ppo_stack,takecover"],
    "takecover_sac_stack": ["takecover,sac_stack"],
    "carracing_ppo_stack": ["carracing,ppo_stack"],
    "carracing_sac_stack": ["carracing,sac_stack"],
    "takecover_ppo_stack_cpu": ["takecover,ppo_stack,cpu", "takecover,cpu,ppo_stack", "cpu,ppo_stack,takecover"],
    "takecover_sac_stack_cpu": ["takecover,sac_stack,cpu", "takecover,cpu,sac_stack"],
    "carracing_ppo_stack_cpu": ["carracing,ppo_stack,cpu", "carracing,cpu,ppo_stack"],
    "carracing_sac_stack_cpu": ["carracing,sac_stack,cpu", "carracing,cpu,sac_stack"],
    "smoke_ppo_stack": ["smoke,ppo_stack", "ppo_stack,smoke"],
    "smoke_sac_stack": ["smoke,sac_stack", "sac_stack,smoke"],
}


# Values changed on purpose since the presets replaced the files: (old file) -> {field: value now}.
# The cpu budget's Stage 1 is now 10 epochs of 64 at twice the step size, annealed to 0, with a 3x step
# for the predictor, and Stage 2's step size is annealed (LFA and ppo_stack; sac_stack has no PPO updates
# to anneal). Why each changed, and on which episodes it was measured: docs/configuration.md, docs/protocol.md.
_LFA_CPU = {"train.pretrain_epochs": 10, "train.pretrain_batch": 64, "optim.pretrain_lr_scale": 2.0,
            "optim.pretrain_anneal_lr": True, "optim.pred_lr_scale": 3.0, "optim.anneal_lr": True}
CHANGED = {**{name: _LFA_CPU for name in ("takecover_cpu", "carracing_cpu", "defendline_cpu")},
           **{name: {"optim.anneal_lr": True} for name in ("takecover_ppo_stack_cpu", "carracing_ppo_stack_cpu")}}


def _flat(d, prefix=""):
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def _as_json(config) -> dict:
  return json.loads(json.dumps(_flat(config.to_dict())))


def assert_same_as_old(config, name):
  """`config` is old file `name`'s config: equal on every field, except one whose default has changed since
  (then the old file's value no longer says what the preset should be); a field added since is the default
  unless CHANGED gives the preset's value."""
  got, want = _as_json(config), dict(OLD[name], **CHANGED.get(name, {}))
  then, now = FIXTURE["default"], _as_json(config_lib.default_config())
  assert set(got) == set(now)
  diff = {k: (got[k], want.get(k, now[k])) for k in got
          if (k not in want and got[k] != now[k])
          or (k in want and then.get(k, now[k]) == now[k] and got[k] != want[k])}
  assert not diff, f"{name}: field -> (preset, old file): {diff}"


def test_the_fixture_covers_every_old_file():
  assert set(OLD) == set(SPECS)
  assert len(OLD) == 17


@pytest.mark.parametrize("name", sorted(SPECS))
def test_presets_give_the_old_files_configs(name):
  for spec in SPECS[name]:
    assert_same_as_old(presets.get_config(spec), name)
  assert presets.legacy_spec(name) == SPECS[name][0]


@pytest.mark.parametrize("name", sorted(SPECS))
def test_old_names_and_paths_still_load(name, monkeypatch, tmp_path):
  monkeypatch.chdir(ROOT)
  for form in (name, f"configs/{name}.py", str(ROOT / "configs" / f"{name}.py"),
               f"configs/experiment.py:{SPECS[name][0]}", str(ROOT / "configs" / f"experiment.py:{SPECS[name][-1]}")):
    assert_same_as_old(presets.load_config_file(form), name)
  monkeypatch.chdir(tmp_path)  # outside the checkout: configs/experiment.py is not there, the preset is
  assert_same_as_old(presets.load_config_file(f"configs/experiment.py:{SPECS[name][0]}"), name)
  assert_same_as_old(presets.load_config_file(f"configs/{name}.py"), name)


def test_experiment_file_defaults_to_takecover_and_a_copied_file_still_loads(tmp_path, monkeypatch):
  monkeypatch.chdir(ROOT)
  assert_same_as_old(presets.load_config_file("configs/experiment.py"), "takecover")
  assert_same_as_old(presets.load_config_file("experiment"), "takecover")
  mine = tmp_path / "mine.py"
  mine.write_text("from lfa_jax import presets\n\n\ndef get_config(spec='carracing,cpu'):\n"
                  "  c = presets.get_config(spec)\n  c.train.num_envs = 4\n  return c\n")
  c = presets.load_config_file(str(mine))
  assert (c.env_name, c.train.num_envs, c.train.total_steps) == ("carracing", 4, 200_000)
  assert presets.load_config_file(f"{mine}:takecover,sac_stack").algo == "sac_stack"
  # A file of an old name that exists wins over the preset of that name.
  (tmp_path / "configs").mkdir()
  (tmp_path / "configs" / "takecover_cpu.py").write_text(mine.read_text())
  assert presets.load_config_file(str(tmp_path / "configs" / "takecover_cpu.py")).env_name == "carracing"
  (tmp_path / "configs" / "bad.py").write_text("def get_config():\n  c = __import__('lfa_jax.presets').presets"
                                                ".get_config('smoke')\n  c.train.total_stepz = 1\n  return c\n")
  with pytest.raises(KeyError, match="unknown config key 'train.total_stepz'"):
    presets.load_config_file(str(tmp_path / "configs" / "bad.py"))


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
    ("takecover_cpu", r"'takecover_cpu' is 'takecover,cpu'"),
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
  if spec != "takecover_cpu":  # an old name, which load_config_file takes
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
  for form, name in (("configs/takecover_cpu.py", "takecover_cpu"), ("takecover,cpu,ppo_stack", "takecover_ppo_stack_cpu"),
                     ("configs/experiment.py:smoke,sac_stack", "smoke_sac_stack"), ("smoke_ppo_stack", "smoke_ppo_stack")):
    fv = flags.FlagValues()
    holder = presets.config_flag("config", flag_values=fv)
    argv = ["prog", f"--config={form}", "--config.seed=7", "--config.train.num_envs=2"]
    monkeypatch.setattr(sys, "argv", argv)
    fv(argv)
    c = holder.value
    assert (c.seed, c.train.num_envs) == (7, 2)
    with c.unlocked():
      c.seed, c.train.num_envs = 0, OLD[name]["train.num_envs"]
    assert_same_as_old(c, name)
    with pytest.raises(AttributeError):  # locked, as config_flags' configs are
      c.train.total_stepz = 1
  fv = flags.FlagValues()
  holder = presets.config_flag("cfg", default="smoke", flag_values=fv)
  monkeypatch.setattr(sys, "argv", ["prog"])
  fv(["prog"])
  assert_same_as_old(holder.value, "smoke")
  fv = flags.FlagValues()
  presets.config_flag("config", flag_values=fv)
  monkeypatch.setattr(sys, "argv", ["prog", "--config=takecover,dreamer"])
  with pytest.raises(flags.IllegalFlagValueError, match="unknown preset block"):
    fv(["prog", "--config=takecover,dreamer"])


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
