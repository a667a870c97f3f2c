"""The default experiment config: every field, its comment and its checks.

Every field has a one-line comment. Experiments (`lfa_jax.presets`, and config files
such as `configs/experiment.py`) start from `default_config()` and override fields;
they never add new ones. `validate(config)` rejects keys that the default does not
know, so a typo is an error and not a silent no-op. Loading a `--config` by name,
path or preset is `lfa_jax.presets.load_config_file`; a workdir's saved config.json is
read through `from_saved`, which holds it to every key of the default, no more and no less.
"""

from __future__ import annotations

from typing import Any, Mapping

import ml_collections

from lfa_jax.errors import ConfigError, ConfigKeyError

VARIANTS = ("joint", "nodp", "rnn_pred", "fixedrep")
# How the seeds of a multi-seed update run (lfa_jax.run.seeds); train.seed_exec is one of them or 'auto'.
SEED_EXECS = ("vmap", "map", "loop")
ALGOS = ("lfa", "ppo_stack", "sac_stack")
INPUT_NORMS = ("none", "frame")
# The values of net.conv_impl: the conv implementations of lfa_jax.nets.layers (one function, three kernels).
CONV_IMPLS = ("flax", "matmul", "gemm")
COMPUTE_DTYPES = ("float32", "bfloat16", "auto")
RECONS = ("bce", "mse", "gaussian")
# How an LFA agent acts in an evaluation (eval.policy, and bin/evaluate.py --policy besides 'random').
EVAL_POLICIES = ("greedy", "sample")
BASELINES = ALGOS[1:]


def default_config() -> ml_collections.ConfigDict:
  """Paper-faithful defaults, for Take Cover."""
  c = ml_collections.ConfigDict()
  # Environment name for `lfa_jax.envs.make_env`: carracing, takecover, defendline, toy or a gymnasium id.
  c.env_name = "takecover"
  # Seed for environments, network init, random actions and exploration noise.
  c.seed = 0
  # Ablation variant: joint (full LFA), nodp, rnn_pred or fixedrep.
  c.variant = "joint"
  # Algorithm: 'lfa' (this agent), or the frame-stack baselines 'ppo_stack' / 'sac_stack' (lfa_jax/agents).
  c.algo = "lfa"

  c.env = ml_collections.ConfigDict()
  # Simulator frames per agent step; 0 means the environment's default (4 ViZDoom, 1 CarRacing).
  c.env.frame_skip = 0
  # Keep vizdoom's extra no-op action (the paper's action counts exclude it).
  c.env.noop = False
  # Side of the square observation handed to the agent.
  c.env.image_size = 96
  # ViZDoom episode time limit in tics (0: none, the shipped cfgs end only on death); a cut is a truncation.
  c.env.episode_timeout = 0
  # Frames stacked as input channels (frame-stack baselines only; 4 in their configs). LFA takes 1: no stack.
  c.env.frame_stack = 1

  c.net = ml_collections.ConfigDict()
  # Latent size D.
  c.net.latent_dim = 32
  # Encoder conv filters (kernel 4, stride 2, padding 1); the decoder mirrors them.
  c.net.channels = (32, 64, 128, 256)
  # Hidden width of the predictor, actor, critic and Q MLPs.
  c.net.hidden = 256
  # Conv implementation: 'flax' (nn.Conv / nn.ConvTranspose), 'matmul' or 'gemm' (same function, fast on CPU).
  c.net.conv_impl = "gemm"
  # Dtype of conv/matmul compute; params stay float32. 'float32', 'bfloat16' or 'auto' (lfa_jax.hardware: resolved at start).
  c.net.compute_dtype = "float32"
  # Add the optional state-action value head Q(x, a), regressed on the GAE returns.
  c.net.q_head = False
  # LSTM predictor width for the rnn_pred variant (2 layers).
  c.net.lstm_hidden = 256
  # Initial value of the Gaussian policy's state-independent log-std.
  c.net.init_log_std = -0.5
  # Initial Gaussian policy mean per action dimension, before clipping (() = zeros; CarRacing: gas on, brake off).
  c.net.init_action_mean = ()
  # Encoder input scaling: 'none' (pixels / 255, the paper's) or 'frame' (each frame's channels standardised
  # to mean 0, std 1). 'frame': raw ViZDoom frames are dim and flat, and half the encoder's units never fired.
  c.net.input_norm = "frame"
  # Feedforward predictor as z_t + MLP(z_t, a_t) (True) or MLP(z_t, a_t) (False, the paper's).
  c.net.pred_residual = False

  c.loss = ml_collections.ConfigDict()
  # Reconstruction likelihood on [0,1] pixels: 'bce' (Bernoulli, the paper's), 'mse' (unit-variance Gaussian up
  # to scale) or 'gaussian' (std loss.recon_sigma). 'gaussian': under 'bce' the VAE collapsed to the mean frame.
  c.loss.recon = "gaussian"
  # Std of the 'gaussian' reconstruction likelihood, in [0, 1] pixel units.
  c.loss.recon_sigma = 0.1
  # Weight of the closed-form KL to N(0, I).
  c.loss.beta = 0.5
  # Free nats per latent dimension: the loss charges each dimension's batch-mean KL at least this (0: plain KL).
  c.loss.free_bits = 0.0
  # Weight of the latent prediction MSE in the representation loss.
  c.loss.pred_coef = 1.0
  # Weight of the PPO loss recomputed through the encoder in the representation loss.
  c.loss.policy_coef = 0.1
  # Multiplies the critic's regression (value_coef, q_coef) inside that policy term only; the PPO update
  # keeps value_coef. 0 leaves the encoder the clipped surrogate and the entropy bonus.
  c.loss.rep_critic_scale = 1.0
  # Stop the gradient through the prediction target mu_{t+1}.
  c.loss.stop_grad_target = True
  # PPO clip range.
  c.loss.clip = 0.2
  # Value-loss coefficient (not in the paper).
  c.loss.value_coef = 0.5
  # Entropy bonus coefficient.
  c.loss.entropy_coef = 0.01
  # Q-head regression coefficient (only with net.q_head).
  c.loss.q_coef = 0.5
  # Rewards are multiplied by this inside the learner (GAE, value targets); logged returns stay native.
  c.loss.reward_scale = 1.0
  # Discount factor.
  c.loss.gamma = 0.99
  # GAE lambda.
  c.loss.lam = 0.95
  # Normalise advantages per minibatch.
  c.loss.normalize_advantages = True

  c.optim = ml_collections.ConfigDict()
  # Adam learning rate for every component.
  c.optim.lr = 3e-4
  # Adam beta1.
  c.optim.b1 = 0.9
  # Adam beta2.
  c.optim.b2 = 0.999
  # Decoupled weight decay (AdamW style).
  c.optim.weight_decay = 1e-5
  # Global-norm gradient clipping.
  c.optim.max_grad_norm = 1.0
  # The predictor's step size relative to lr (its Adam updates are multiplied by this; 1: the same lr).
  c.optim.pred_lr_scale = 1.0
  # Stage 1's step size for the representation relative to lr (its Adam updates are multiplied by this
  # during pre-training only; Stage 2 and PPO keep lr; 1: the same lr).
  c.optim.pretrain_lr_scale = 1.0
  # Anneal the step size of the RL stage linearly to 0 (CleanRL's anneal_lr): PPO update k of N runs at
  # lr x (1 - k / N), and Stage 2's representation updates take their rollout's value; Stage 1 keeps its
  # own. PPO agents only (lfa, ppo_stack). False: a constant lr, the paper's.
  c.optim.anneal_lr = False
  # Anneal Stage 1's step size linearly to 0 over its planned updates (pretrain_epochs x full batches
  # an epoch): update k of N runs at pretrain_lr_scale x lr x (1 - k / N). Stage 2 starts again at lr.
  # False: a constant step size, the paper's.
  c.optim.pretrain_anneal_lr = False

  c.train = ml_collections.ConfigDict()
  # Total environment (agent) steps, pre-training included.
  c.train.total_steps = 1_000_000
  # Stage 1: random-policy steps collected for pre-training (N_pretrain).
  c.train.pretrain_steps = 50_000
  # Stage 1: epochs over the pre-training data (M).
  c.train.pretrain_epochs = 100
  # Batch size of the representation updates (and of pre-training, unless pretrain_batch is set).
  c.train.rep_batch = 256
  # Batch size of Stage 1's pre-training steps; 0: the same as rep_batch.
  c.train.pretrain_batch = 0
  # Environment steps between representation updates.
  c.train.rep_every = 100
  # Rollout samples fed to the policy term of each representation update.
  c.train.policy_batch = 256
  # Parallel environments.
  c.train.num_envs = 8
  # Steps per environment per rollout (rollout = num_envs * rollout_len samples).
  c.train.rollout_len = 256
  # PPO epochs per rollout.
  c.train.ppo_epochs = 10
  # PPO minibatch size.
  c.train.minibatch = 64
  # PPO early stop: an update stops at its first minibatch whose approx KL to the acting
  # policy exceeds 1.5 x target_kl (as in Stable-Baselines3); 0 never stops (the paper's PPO).
  c.train.target_kl = 0.0
  # Exploration noise std at the start of training (continuous actions only).
  c.train.noise_start = 0.1
  # Exploration noise std at the end of training.
  c.train.noise_end = 0.01
  # Replay capacity in transitions (uint8 images).
  c.train.replay_capacity = 100_000
  # Actor mode: 'sync' (strictly on-policy) or 'pipelined' (one update of policy lag).
  c.train.actor_mode = "sync"
  # Environment worker processes; 0 steps every env in the learner's process.
  c.train.env_workers = 1
  # Seed axis of multi-seed updates (lfa_jax.run.seeds): 'vmap', 'map' (lax.map), 'loop' (a jit per seed), 'auto'.
  c.train.seed_exec = "auto"
  # Truncated BPTT length of the rnn_pred variant.
  c.train.bptt = 20
  # Consecutive non-finite (skipped) updates of a seed after which the run stops with an error; 0: never.
  c.train.max_nonfinite_steps = 20

  c.sac = ml_collections.ConfigDict()
  # SAC minibatch size (replay: train.replay_capacity transitions; optimiser: optim.*; discount: loss.gamma).
  c.sac.batch = 256
  # Uniform random environment steps before the first SAC update (they fill the replay).
  c.sac.learning_starts = 10_000
  # Environment steps (transitions, summed over envs) per SAC gradient update.
  c.sac.update_every = 1
  # Polyak rate of the target encoder and target critics: target <- tau * online + (1 - tau) * target.
  c.sac.tau = 0.005
  # Initial entropy temperature alpha (tuned automatically towards the target entropy).
  c.sac.init_alpha = 0.1
  # Discrete SAC target entropy as a fraction of the maximum log(n) (Christodoulou 2019: 0.98); continuous uses -A.
  c.sac.target_entropy_scale = 0.98

  c.eval = ml_collections.ConfigDict()
  # Environment steps between evaluations.
  c.eval.every = 10_000
  # Episodes per evaluation.
  c.eval.episodes = 10
  # How the in-training evaluations (which choose the best checkpoint) act: 'greedy' (the policy's
  # mode: argmax, or the Gaussian's mean) or 'sample' (LFA only: the policy's own distribution,
  # without exploration noise, as `bin/evaluate.py --policy sample`). A continuous policy whose std
  # stays wide can drive well sampled and badly at its mean.
  c.eval.policy = "greedy"
  # Added to the seed for evaluation environments, so they never repeat training ones.
  c.eval.seed_offset = 1_000_003
  # Held-out random-policy frames for the representation-health metrics (rep/*) at each evaluation; 0: off.
  c.eval.health_frames = 1024

  c.log = ml_collections.ConfigDict()
  # Environment steps between checkpoints.
  c.log.checkpoint_every = 20_000
  # Stage 1 pre-training updates between checkpoints (a kill -9 loses at most this many; they resume mid-epoch).
  c.log.pretrain_checkpoint_every = 500
  # Most recent checkpoints kept (the best by eval return is kept as well).
  c.log.keep = 3
  # Write TensorBoard event files beside metrics.jsonl.
  c.log.tensorboard = True
  # Store the replay buffer in checkpoints, so a resumed run continues with the same data.
  c.log.save_replay = True
  # Machine of the run's latest start (CPU model, bf16 flags, JAX backend); set at start by lfa_jax.hardware.
  c.log.machine = ""
  return c


def pretrain_batch(config) -> int:
  """Stage 1's batch size: train.pretrain_batch, or train.rep_batch where it is 0.
  `config` is a ConfigDict or its frozen dict."""
  t = config["train"]
  return int(t["pretrain_batch"] or t["rep_batch"])


def pretrain_pairs(config) -> int:
  """The most (s_t, a_t, s_t+1) pairs Stage 1's replay holds after its random steps.

  The replay keeps min(train.pretrain_steps, train.replay_capacity) steps, and each of the
  train.num_envs streams loses one pair at its last step (episode ends lose a few more).
  `config` is a ConfigDict or its frozen dict.
  """
  t = config["train"]
  return max(0, min(int(t["pretrain_steps"]), int(t["replay_capacity"])) - int(t["num_envs"]))


def _is_group(value: Any) -> bool:
  # ConfigDict is not a collections.abc.Mapping, so test for it by name too.
  return isinstance(value, (Mapping, ml_collections.ConfigDict))


def _check_keys(config: Mapping[str, Any], reference: Mapping[str, Any], path: str) -> None:
  for key in config.keys():
    if key not in reference:
      valid = ", ".join(sorted(reference.keys()))
      raise ConfigKeyError(f"unknown config key '{path}{key}'; valid keys here: {valid}")
    value, ref = config[key], reference[key]
    if _is_group(ref) != _is_group(value):
      raise ConfigKeyError(f"config key '{path}{key}' must be a {'group' if _is_group(ref) else 'value'}")
    if _is_group(ref):
      _check_keys(value, ref, f"{path}{key}.")


# Valid ranges of the numeric fields: (field, kind, low, high, note). kind 'int' or 'float'; low / high
# are inclusive bounds, None for unbounded, or strings "(x" / "x)" for exclusive ones.
NUMERIC_RANGES = (
    ("seed", "int", 0, None, ""),
    ("env.frame_skip", "int", 0, None, "0: the env's default"),
    ("env.image_size", "int", 1, None, ""),
    ("env.episode_timeout", "int", 0, None, "0: none"),
    ("net.latent_dim", "int", 1, None, ""),
    ("net.hidden", "int", 1, None, ""),
    ("net.lstm_hidden", "int", 1, None, ""),
    ("loss.beta", "float", 0, None, ""),
    ("loss.pred_coef", "float", 0, None, ""),
    ("loss.policy_coef", "float", 0, None, ""),
    ("loss.rep_critic_scale", "float", 0, None, ""),
    ("loss.clip", "float", "(0", None, ""),
    ("loss.value_coef", "float", 0, None, ""),
    ("loss.entropy_coef", "float", 0, None, ""),
    ("loss.q_coef", "float", 0, None, ""),
    ("loss.reward_scale", "float", "(0", None, ""),
    ("loss.gamma", "float", 0, 1, ""),
    ("loss.lam", "float", 0, 1, ""),
    ("optim.lr", "float", "(0", None, ""),
    ("optim.b1", "float", 0, "1)", ""),
    ("optim.b2", "float", 0, "1)", ""),
    ("optim.weight_decay", "float", 0, None, ""),
    ("optim.max_grad_norm", "float", "(0", None, ""),
    ("optim.pred_lr_scale", "float", "(0", None, ""),
    ("optim.pretrain_lr_scale", "float", "(0", None, ""),
    ("train.total_steps", "int", 1, None, ""),
    ("train.pretrain_steps", "int", 0, None, ""),
    ("train.pretrain_epochs", "int", 0, None, ""),
    ("train.rep_batch", "int", 1, None, ""),
    ("train.pretrain_batch", "int", 0, None, "0: train.rep_batch"),
    ("train.rep_every", "int", 1, None, "env steps between representation updates"),
    ("train.policy_batch", "int", 1, None, ""),
    ("train.num_envs", "int", 1, None, ""),
    ("train.rollout_len", "int", 1, None, ""),
    ("train.ppo_epochs", "int", 1, None, ""),
    ("train.minibatch", "int", 1, None, ""),
    ("train.target_kl", "float", 0, None, "0: no early stop"),
    ("train.noise_start", "float", 0, None, ""),
    ("train.noise_end", "float", 0, None, ""),
    ("train.replay_capacity", "int", 2, None, ""),
    ("train.env_workers", "int", 0, None, "0: envs in the learner's process"),
    ("train.bptt", "int", 1, None, ""),
    ("train.max_nonfinite_steps", "int", 0, None, "0: never stop"),
    ("sac.batch", "int", 1, None, ""),
    ("sac.learning_starts", "int", 0, None, ""),
    ("sac.update_every", "int", 1, None, ""),
    ("sac.init_alpha", "float", "(0", None, ""),
    ("sac.target_entropy_scale", "float", 0, 1, ""),
    ("eval.every", "int", 1, None, "env steps between evaluations"),
    ("eval.episodes", "int", 1, None, ""),
    ("eval.seed_offset", "int", 0, None, ""),
    ("log.checkpoint_every", "int", 1, None, "env steps between checkpoints"),
    ("log.pretrain_checkpoint_every", "int", 0, None, "0: only at the end of Stage 1"),
    ("log.keep", "int", 1, None, ""),
)

_MISSING = object()


def _field(config: Mapping[str, Any], path: str):
  node = config
  for part in path.split("."):
    if not _is_group(node) or part not in node:
      return _MISSING
    node = node[part]
  return node


def _range_text(low, high) -> str:
  lo = "" if low is None else (f"> {str(low)[1:]}" if isinstance(low, str) else f">= {low}")
  hi = "" if high is None else (f"< {str(high)[:-1]}" if isinstance(high, str) else f"<= {high}")
  return " and ".join(x for x in (lo, hi) if x)


def _check_ranges(config: Mapping[str, Any]) -> None:
  """Raises ValueError naming the field and its valid range for a numeric field out of range or of the wrong type."""
  for path, kind, low, high, note in NUMERIC_RANGES:
    value = _field(config, path)
    if value is _MISSING:
      continue
    want = "an integer" if kind == "int" else "a number"
    why = f" ({note})" if note else ""
    ok_type = isinstance(value, int) if kind == "int" else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
      raise ConfigError(f"{path} must be {want} {_range_text(low, high)}{why}, got {value!r}")
    lo = float(str(low).strip("(")) if low is not None else None
    hi = float(str(high).strip(")")) if high is not None else None
    if ((lo is not None and (value <= lo if isinstance(low, str) else value < lo))
        or (hi is not None and (value >= hi if isinstance(high, str) else value > hi))):
      raise ConfigError(f"{path} must be {want} {_range_text(low, high)}{why}, got {value!r}")
  channels = _field(config, "net.channels")
  if channels is not _MISSING:
    if (not isinstance(channels, (tuple, list)) or not channels
        or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in channels)):
      raise ConfigError(f"net.channels must be a non-empty tuple of integers >= 1, got {channels!r}")
    size = _field(config, "env.image_size")
    if size is not _MISSING and size % 2 ** len(channels):
      raise ConfigError(f"env.image_size must be divisible by 2 ** len(net.channels) = {2 ** len(channels)} "
                       f"(each conv halves it), got {size}")
  algo = config["algo"]
  total, pretrain = _field(config, "train.total_steps"), _field(config, "train.pretrain_steps")
  if algo == "lfa" and total is not _MISSING and pretrain is not _MISSING and total <= pretrain:
    raise ConfigError(f"train.total_steps ({total}) must be > train.pretrain_steps ({pretrain}): Stage 2, and "
                     f"every evaluation, runs from train.pretrain_steps to train.total_steps")


def validate(config: Mapping[str, Any]) -> Mapping[str, Any]:
  """Raises on keys the default config does not have, on bad enum values and on numeric fields out of range.

  `config` holds every key of `default_config()` (an experiment starts from it; a saved one passes `from_saved`).
  """
  _check_keys(config, default_config(), "")
  _check_ranges(config)
  net, train, loss, sac, evals = config["net"], config["train"], config["loss"], config["sac"], config["eval"]
  algo = config["algo"]
  if config["variant"] not in VARIANTS:
    raise ConfigError(f"unknown variant '{config['variant']}'; expected one of {VARIANTS}")
  if algo not in ALGOS:
    raise ConfigError(f"unknown algo {algo!r}; expected one of {ALGOS}")
  enums = (("net.conv_impl", net["conv_impl"], CONV_IMPLS), ("net.compute_dtype", net["compute_dtype"], COMPUTE_DTYPES),
           ("train.seed_exec", train["seed_exec"], ("auto", *SEED_EXECS)), ("loss.recon", loss["recon"], RECONS),
           ("net.input_norm", net["input_norm"], INPUT_NORMS), ("eval.policy", evals["policy"], EVAL_POLICIES))
  for name, value, allowed in enums:
    if value not in allowed:
      raise ConfigError(f"{name} must be one of {allowed}, got {value!r}")
  frame_stack = config["env"]["frame_stack"]
  if not isinstance(frame_stack, int) or frame_stack < 1:
    raise ConfigError(f"env.frame_stack must be an integer >= 1 (frames stacked as channels), got {frame_stack!r}")
  if algo == "lfa" and frame_stack != 1:
    raise ConfigError(f"algo 'lfa' takes no frame stack; env.frame_stack must be 1, got {frame_stack}")
  if not 0.0 < sac["tau"] <= 1.0:
    raise ConfigError(f"sac.tau must be in (0, 1], got {sac['tau']!r}")
  if not loss["recon_sigma"] > 0:
    raise ConfigError(f"loss.recon_sigma must be > 0 (a std in [0, 1] pixel units, e.g. 0.1), got {loss['recon_sigma']!r}")
  if not loss["free_bits"] >= 0:
    raise ConfigError(f"loss.free_bits must be >= 0 nats per dimension, got {loss['free_bits']!r}")
  if evals["policy"] != "greedy" and algo != "lfa":
    raise ConfigError(f"eval.policy {evals['policy']!r} is for algo 'lfa'; the baselines ({algo!r} here) evaluate "
                      f"their greedy policy: leave eval.policy at 'greedy'")
  if config["optim"]["anneal_lr"] and algo == "sac_stack":
    raise ConfigError("optim.anneal_lr anneals PPO's step size over its updates (algo 'lfa' or 'ppo_stack'); "
                      "sac_stack has no PPO updates: leave optim.anneal_lr False")
  return config


def _flat_keys(d: Mapping[str, Any], prefix: str = "") -> set:
  keys = set()
  for k, v in d.items():
    keys |= _flat_keys(v, f"{prefix}{k}.") if _is_group(v) else {f"{prefix}{k}"}
  return keys


def from_saved(saved: Mapping[str, Any], where: Any = "config.json") -> ml_collections.ConfigDict:
  """The validated ConfigDict of a config saved as JSON (a workdir's config.json), lists back to tuples.

  Nothing is filled in: `saved` must hold every key of `default_config()` and no other. A missing or
  unknown key raises ConfigKeyError in one line naming them and `where` (the file).
  """
  want, have = _flat_keys(default_config()), _flat_keys(saved)
  missing, unknown = sorted(want - have), sorted(have - want)
  if missing or unknown:
    what = "; ".join(part for part in (f"it lacks {', '.join(missing)}" if missing else "",
                                       f"it has unknown key(s) {', '.join(unknown)}" if unknown else "") if part)
    raise ConfigKeyError(f"{where} is not a config of this version ({what}): write every key of "
                         f"lfa_jax.config.default_config() into it, with the values the run trained with")

  def to_tuples(d):
    return {k: to_tuples(v) if _is_group(v) else (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
  return validate(ml_collections.ConfigDict(to_tuples(saved)))


def apply_cpu_budget(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Changes only what cannot fit a 2-core CPU machine in a session; every other paper value stays.

  One line per change; the measurements behind each, and the episode set each was chosen on, are in
  docs/protocol.md (defaults chosen by measurement) and docs/configuration.md (the cpu budget).

  * train.total_steps 1M -> 200k: the budget that fits one long background run.
  * train.pretrain_steps 50k -> 10k, train.pretrain_epochs 100 -> 10: a Stage 1 of minutes, not hours.
  * train.pretrain_batch 64, optim.pretrain_lr_scale 2: more, cheaper Stage 1 updates at twice the step size.
  * optim.pretrain_anneal_lr True: Stage 1's step size falls linearly to 0 over its updates.
  * optim.pred_lr_scale 1 -> 3: the predictor's Adam steps 3 times larger (the predictor's only).
  * optim.anneal_lr True: Stage 2's step sizes fall linearly to 0 over its PPO updates (CleanRL's anneal_lr).
  * train.rep_every 100 -> 200: half the representation updates in Stage 2.
  * train.policy_batch 256 -> 128: the policy term's encoder pass is the third largest cost.
  * net.compute_dtype float32 -> 'auto': bfloat16 where the CPU computes it natively or on a GPU (lfa_jax.hardware).
  * sac.update_every 1 -> 8, sac.batch 256 -> 128: the sac_stack baseline's updates fit a day (baseline_config).
  """
  c.train.total_steps = 200_000
  c.train.pretrain_steps = 10_000
  c.train.pretrain_epochs = 10
  c.train.pretrain_batch = 64
  c.optim.pretrain_lr_scale = 2.0
  c.optim.pretrain_anneal_lr = True
  c.optim.pred_lr_scale = 3.0
  c.optim.anneal_lr = True
  c.train.rep_every = 200
  c.train.policy_batch = 128
  c.net.compute_dtype = "auto"
  # Read by the sac_stack baseline only (`baseline_config`), so its cpu configs follow from LFA's.
  c.sac.update_every = 8
  c.sac.batch = 128
  return c


def baseline_config(c: ml_collections.ConfigDict, algo: str, frame_stack: int = 4) -> ml_collections.ConfigDict:
  """The frame-stack baseline `algo` on the experiment of LFA config `c` (a copy; `c` is unchanged).

  Same env, seeds, step budget, evaluation, optimiser and PPO/SAC fields; the baseline sets
  `algo`, stacks `frame_stack` frames as input channels (4 by default) and has no Stage 1: every
  step of train.total_steps is an RL step (pretraining zeroed, so config.json says so).
  Its optim.pred_lr_scale is 1 (there is no predictor). `sac_stack` also turns optim.anneal_lr
  off: it anneals PPO's updates, and SAC makes none.
  The LFA-only fields it carries (VAE, predictor, rep_every, ...) are unused.
  """
  if algo not in BASELINES:
    raise ConfigError(f"{algo!r} is not a frame-stack baseline; expected one of {BASELINES}")
  c = c.copy_and_resolve_references()
  with c.unlocked():
    c.algo = algo
    c.variant = "joint"
    c.env.frame_stack = frame_stack
    c.train.pretrain_steps = 0
    c.train.pretrain_epochs = 0
    c.train.pretrain_batch = 0
    c.optim.pretrain_lr_scale = 1.0  # no Stage 1 to scale or anneal
    c.optim.pretrain_anneal_lr = False
    c.optim.pred_lr_scale = 1.0  # no predictor
    if algo == "sac_stack":
      c.optim.anneal_lr = False  # it anneals PPO's updates; SAC makes none
  return validate(c)
