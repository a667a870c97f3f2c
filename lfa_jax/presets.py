"""Experiment presets: every experiment is a comma-separated list of blocks.

  get_config("takecover")                  LFA on Take Cover, the paper's 1M steps
  get_config("takecover,cpu")              the same within a 2-core CPU machine's budget
  get_config("takecover,cpu,ppo_stack")    the ppo_stack baseline on that experiment
  get_config("defendline,cpu,sac_stack")   the sac_stack baseline on Defend the Line at the cpu budget
  get_config("smoke,rnn_pred")             the rnn_pred variant on the toy task

On the command line: `--config configs/experiment.py:takecover,cpu,ppo_stack` (or, through
`lfa_jax.presets.load_config_file`, just `takecover,cpu,ppo_stack`).

Blocks come in four kinds (`BLOCKS`):

  environment  exactly one    takecover, carracing, defendline, smoke (the toy task for tests and demos)
  budget       at most one    cpu (`lfa_jax.config.apply_cpu_budget`; not with smoke, which is sized for a CPU)
  algorithm    at most one    lfa (the default), ppo_stack, sac_stack
  variant      at most one    joint (the default), nodp, rnn_pred, fixedrep; LFA only

Order rule: a spec names at most one block of each kind, so the order it is written in does not
matter. The blocks are applied in kind order, whatever order they are written in:

  1. the environment (`default_config()` plus the environment's settings);
  2. the budget;
  3. the variant;
  4. the algorithm: a baseline is `lfa_jax.config.baseline_config` of the LFA experiment built
     so far (same env, seeds, budget and evaluation; a 4-frame stack; no Stage 1);
  5. the environment's own settings for that algorithm, if it has any (smoke's baselines run
     shorter: `smoke,sac_stack` is 4,096 steps with a smaller SAC batch).

So `takecover,cpu,ppo_stack` and `takecover,ppo_stack,cpu` are the same config: the ppo_stack
baseline on the cpu-budget Take Cover experiment, with the same 200k steps and bfloat16 compute
as LFA's, and no Stage 1 (the cpu budget's shorter Stage 1 does not come back after the baseline
dropped it). A spec with two blocks of one kind, or none of the environment, is an error.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable, Mapping, Optional

import ml_collections
from absl import flags as absl_flags

from lfa_jax import config as config_lib
from lfa_jax.errors import ConfigError

# A flag that `config_flag` defines belongs to the script that calls it (its --help lists it), not to this module.
absl_flags.disclaim_key_flags()

KINDS = ("environment", "budget", "algorithm", "variant")
# The config file of the checkout (configs/experiment.py), whose get_config(spec) is `get_config`, and its default spec.
EXPERIMENT_FILE = "experiment.py"
DEFAULT_SPEC = "takecover"
# What the spec gets for a kind it does not name (None: nothing; the environment has no default).
DEFAULTS = {"environment": None, "budget": None, "algorithm": "lfa", "variant": "joint"}

Setter = Callable[[ml_collections.ConfigDict], None]


@dataclasses.dataclass(frozen=True)
class Block:
  """One preset block: its name, kind, a line on what it is, and what it sets."""
  name: str
  kind: str
  doc: str
  apply: Setter
  # Environments only: settings after the algorithm, per algorithm (step 5 of the order rule).
  algo_settings: Mapping[str, Setter] = dataclasses.field(default_factory=dict)
  # Environments only: whether the cpu budget applies (smoke is already sized for a CPU).
  takes_budget: bool = True


# ---------------------------------------------------------------------------------------------
# Environments.


def _takecover(c: ml_collections.ConfigDict) -> None:
  c.env_name = "takecover"
  # World Models' Take Cover protocol caps an episode at 2100 tics; a cut is a truncation.
  c.env.episode_timeout = 2100
  # +1 a tic at frame skip 4 is +4 a step, returns near 400 at gamma 0.99: the value loss (~1e3)
  # swamped the clipped gradients in a first run. 0.1 keeps value targets near 40.
  c.loss.reward_scale = 0.1


def _carracing(c: ml_collections.ConfigDict) -> None:
  c.env_name = "carracing"
  # Steer 0, gas 0.5, brake -1.0 before clipping to [0, 1]: at the initial std the car accelerates
  # (mean gas 0.50) and rarely brakes (brake > 0 on about 5% of steps). Why: docs/design.md, CarRacing's pedals.
  c.net.init_action_mean = (0.0, 0.5, -1.0)


def _defendline(c: ml_collections.ConfigDict) -> None:
  c.env_name = "defendline"


def _smoke(c: ml_collections.ConfigDict) -> None:
  c.env_name = "toy"
  # 32x32 frames keep every update cheap; the 12-pixel square still fits with room to move.
  c.env.image_size = 32
  c.net.latent_dim = 8
  c.net.channels = (16, 32, 32)
  c.net.hidden = 64
  c.net.compute_dtype = "float32"
  c.train.total_steps = 24_576
  c.train.pretrain_steps = 4_096
  c.train.pretrain_epochs = 8
  c.train.rep_batch = 64
  c.train.rep_every = 64
  c.train.policy_batch = 64
  c.train.num_envs = 8
  c.train.rollout_len = 64
  c.train.ppo_epochs = 4
  c.train.minibatch = 64
  c.train.replay_capacity = 8_192
  c.train.env_workers = 0
  c.eval.every = 8_192
  c.eval.episodes = 8
  c.eval.health_frames = 256
  c.log.checkpoint_every = 8_192
  c.log.tensorboard = False
  c.log.save_replay = True


def _smoke_ppo_stack(c: ml_collections.ConfigDict) -> None:
  # A minute or two on CPU.
  c.train.total_steps = 16_384


def _smoke_sac_stack(c: ml_collections.ConfigDict) -> None:
  c.train.total_steps = 4_096
  c.train.rollout_len = 32
  c.sac.batch = 64
  c.sac.learning_starts = 512
  # One update per 4 transitions (2 per vector step of 8 envs) keeps a CPU run to minutes.
  c.sac.update_every = 4
  c.eval.every = 2_048
  c.log.checkpoint_every = 2_048


# ---------------------------------------------------------------------------------------------
# Budget, variants, algorithms.


def _cpu(c: ml_collections.ConfigDict) -> None:
  config_lib.apply_cpu_budget(c)


def _variant(name: str) -> Setter:
  def apply(c: ml_collections.ConfigDict) -> None:
    c.variant = name
  return apply


def _nothing(c: ml_collections.ConfigDict) -> None:
  del c


_VARIANT_DOCS = {
    "joint": "full LFA (the default)",
    "nodp": "the policy sees mu_t only; no predictor",
    "rnn_pred": ("a 2-layer LSTM predictor of net.lstm_hidden units, truncated BPTT over train.bptt steps; "
                 "the policy sees [mu_t, its prediction]"),
    "fixedrep": "VAE and predictor pre-trained on random data (Stage 1), then frozen",
}
_ALGO_DOCS = {
    "lfa": "the Latent Field Agent (the default)",
    "ppo_stack": ("PPO on 4 stacked frames: LFA's encoder CNN with the stack as input channels, trained end "
                  "to end by the PPO loss (LFA's PPO hyperparameters), no VAE (lfa_jax/agents/ppo_stack.py)"),
    "sac_stack": ("SAC on 4 stacked frames with LFA's encoder CNN: replay of train.replay_capacity "
                  "transitions (single uint8 frames), twin critics with Polyak targets, automatic entropy "
                  "tuning; discrete SAC on ViZDoom and the toy task, tanh-squashed Gaussian actions on "
                  "CarRacing (lfa_jax/agents/sac_stack.py)"),
}


def _blocks() -> dict[str, Block]:
  blocks = [
      Block("takecover", "environment", "ViZDoom Take Cover: 2 actions, frame skip 4, 1M steps, 2100-tic episodes",
            _takecover),
      Block("carracing", "environment", "CarRacing-v3: continuous steer/gas/brake, RGB, frame skip 1, 1M steps",
            _carracing),
      Block("defendline", "environment", "ViZDoom Defend the Line: 3 actions, frame skip 4, 1M steps",
            _defendline),
      Block("smoke", "environment",
            "the toy moving-square task with small networks, for tests and demos (minutes on CPU)", _smoke,
            algo_settings={"ppo_stack": _smoke_ppo_stack, "sac_stack": _smoke_sac_stack}, takes_budget=False),
      Block("cpu", "budget", "within the budget of a 2-core CPU machine (lfa_jax.config.apply_cpu_budget)", _cpu),
  ]
  for algo in config_lib.ALGOS:
    # get_config applies a baseline through baseline_config (step 4 of the order rule); lfa is the default.
    blocks.append(Block(algo, "algorithm", _ALGO_DOCS[algo], _nothing))
  for variant in config_lib.VARIANTS:
    blocks.append(Block(variant, "variant", _VARIANT_DOCS[variant], _variant(variant)))
  return {b.name: b for b in blocks}


BLOCKS: Mapping[str, Block] = _blocks()


def names(kind: str) -> tuple[str, ...]:
  """The block names of one kind, in the order `BLOCKS` lists them."""
  return tuple(b.name for b in BLOCKS.values() if b.kind == kind)


def known_blocks() -> str:
  """One line listing every block by kind, for error messages."""
  rule = {"environment": "exactly one", "budget": "at most one", "algorithm": "at most one, default lfa",
          "variant": "at most one, default joint"}
  return "; ".join(f"{kind} ({rule[kind]}): {', '.join(names(kind))}" for kind in KINDS)


def describe() -> str:
  """Every block with its line, grouped by kind (printable help)."""
  lines = []
  for kind in KINDS:
    lines.append(f"{kind}:")
    lines += [f"  {b.name:<11} {b.doc}" for b in BLOCKS.values() if b.kind == kind]
  return "\n".join(lines)


class PresetError(ValueError):
  """A spec that names an unknown block, two blocks of one kind, or no environment."""


class UnknownBlockError(PresetError):
  """A spec that names a block `BLOCKS` does not have."""


def parse(spec: str) -> dict[str, Block]:
  """The blocks of `spec` by kind (defaults filled in; `budget` absent unless named). Raises PresetError."""
  if not isinstance(spec, str):
    raise PresetError(f"a preset spec is a string of comma-separated block names, got {spec!r}; "
                      f"known blocks: {known_blocks()}")
  items = [s.strip() for s in spec.split(",")]
  if not spec.strip() or any(not s for s in items):
    raise PresetError(f"preset spec {spec!r} has an empty block name; write blocks separated by single commas, "
                      f"e.g. 'takecover,cpu,ppo_stack'. Known blocks: {known_blocks()}")
  unknown = [s for s in items if s not in BLOCKS]
  if unknown:
    raise UnknownBlockError(f"unknown preset block(s) {', '.join(map(repr, unknown))} in {spec!r}; "
                            f"known blocks: {known_blocks()}")
  by_kind: dict[str, list[Block]] = {k: [] for k in KINDS}
  for s in items:
    by_kind[BLOCKS[s].kind].append(BLOCKS[s])
  for kind, found in by_kind.items():
    if len(found) > 1:
      what = "exactly one" if kind == "environment" else "at most one"
      raise PresetError(f"preset {spec!r} names {len(found)} {kind} blocks ({', '.join(b.name for b in found)}); "
                        f"a preset has {what} of: {', '.join(names(kind))}")
  if not by_kind["environment"]:
    raise PresetError(f"preset {spec!r} names no environment; add exactly one of: "
                      f"{', '.join(names('environment'))} (known blocks: {known_blocks()})")
  chosen = {kind: found[0] for kind, found in by_kind.items() if found}
  for kind, default in DEFAULTS.items():
    if kind not in chosen and default is not None:
      chosen[kind] = BLOCKS[default]
  env, algo = chosen["environment"], chosen["algorithm"]
  if "budget" in chosen and not env.takes_budget:
    raise PresetError(f"preset {spec!r}: {env.name} is already sized for a CPU; the {chosen['budget'].name} "
                      f"budget applies to {', '.join(b.name for b in BLOCKS.values() if b.kind == 'environment' and b.takes_budget)}")
  if algo.name != "lfa" and by_kind["variant"]:
    raise PresetError(f"preset {spec!r}: variant {chosen['variant'].name} is an LFA variant, and {algo.name} is a "
                      f"frame-stack baseline (it has none); drop the variant or the baseline")
  return chosen


def get_config(spec: str = DEFAULT_SPEC) -> ml_collections.ConfigDict:
  """The validated config of a preset spec such as 'takecover,cpu,ppo_stack' (module docstring)."""
  chosen = parse(spec)
  c = config_lib.default_config()
  env, algo = chosen["environment"], chosen["algorithm"]
  env.apply(c)
  if "budget" in chosen:
    chosen["budget"].apply(c)
  chosen["variant"].apply(c)
  if algo.name in config_lib.BASELINES:
    c = config_lib.baseline_config(c, algo.name)
  if algo.name in env.algo_settings:
    env.algo_settings[algo.name](c)
  return config_lib.validate(c)


# ----------------------------------------------------------------------------- loading a --config


class ConfigNotFoundError(ConfigError, FileNotFoundError):
  """`load_config_file` was given no existing file and no preset: a missing path, or an unknown name."""



def _load_file(path, args) -> ml_collections.ConfigDict:
  import importlib.util

  spec = importlib.util.spec_from_file_location(f"_lfa_config_{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise AttributeError(f"config file {path} has no get_config() function")
  return config_lib.validate(module.get_config(*args))


def load_config_file(name_or_path) -> ml_collections.ConfigDict:
  """The validated config that `name_or_path` names:

  * a path to a .py file with `get_config()`; `path.py:arg` calls `get_config(arg)`, as
    ml_collections' config_flags does: 'configs/experiment.py:takecover,cpu,ppo_stack';
    'configs/experiment.py[:<spec>]' is `get_config(<spec>)` (default 'takecover') also where
    that file is not there (run from outside the checkout, or an installed package);
  * a preset spec (`lfa_jax.presets`): 'takecover', 'takecover,cpu', 'smoke,sac_stack'.

  An existing file always wins over a preset. A missing file or an unknown name raises
  ConfigNotFoundError (both a FileNotFoundError and a ValueError) listing the preset
  blocks; a spec whose blocks do not combine raises `PresetError` (a ValueError).
  """
  text = str(name_or_path)
  head, colon, arg = text.partition(":")
  known = "known configs: a path to a .py config file, or a preset spec of comma-separated blocks: "
  if head.endswith(".py"):
    path = pathlib.Path(head)
    if path.exists():
      return _load_file(path, (arg,) if colon else ())
    if path.name == EXPERIMENT_FILE and path.parent.name == "configs":
      return get_config(arg if colon else DEFAULT_SPEC)
    raise ConfigNotFoundError(f"config file {path} does not exist; {known}{known_blocks()}")
  if colon:
    raise ConfigNotFoundError(f"{text!r}: only a .py config file takes a ':' argument "
                              f"(configs/experiment.py:takecover,cpu); a preset spec is written alone")
  try:
    return get_config(text)
  except UnknownBlockError as e:
    if "," in text:  # meant as a spec: presets' message says which blocks are unknown
      raise ConfigNotFoundError(str(e)) from e
    raise ConfigNotFoundError(f"no config file or preset named {text!r}; {known}{known_blocks()}") from e


def config_flag(name: str = "config", default: Optional[str] = None,
                help_string: str = "Experiment config: a preset spec (takecover,cpu,ppo_stack) "
                                   "or a config file (configs/experiment.py:takecover,cpu).",
                lock_config: bool = True, flag_values=None):
  """`config_flags.DEFINE_config_file`, but its value goes through `load_config_file`.

  Returns the absl FlagHolder; `.value` is the validated ConfigDict. Every form
  `load_config_file` takes works (`--config takecover,cpu`,
  `--config configs/experiment.py:smoke,sac_stack`), and so do
  config_flags' overrides, `--config.train.total_steps=50000`, applied after loading.
  """
  from ml_collections import config_flags

  flag_values = absl_flags.FLAGS if flag_values is None else flag_values
  holder = config_flags.DEFINE_config_file(name, None, help_string, flag_values=flag_values,
                                           lock_config=lock_config)
  flag_values[name].parser = _ConfigArgParser(name, lock_config)
  if default is not None:
    flag_values.set_default(name, default)
  return holder


class _ConfigArgParser(absl_flags.ArgumentParser):
  """The parser `config_flag` gives its flag: `load_config_file`, its errors as flag errors."""

  def __init__(self, name: str, lock_config: bool):
    self.name = name
    self._lock_config = lock_config

  def parse(self, argument):
    try:
      config = load_config_file(argument)
    except (FileNotFoundError, ValueError, KeyError, TypeError, AttributeError) as e:
      # absl reports a ValueError as `flag --config=...: <message>`.
      raise ConfigError(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)) from e
    if self._lock_config:
      config.lock()
    return config

  def flag_type(self):
    return "config object"
