"""What the frame-stack baselines (ppo_stack, sac_stack) share: the stack encoder, each seed's envs and stacks.

The CNN is LFA's `networks.Encoder` (the same ConvDown stack, conv_impl and
compute_dtype) with the k-frame stack as input channels, each frame normalised as
LFA's encoder input is (`net.input_norm`, `features`). Its Dense head has the
same width as LFA's (2 D: LFA's mu and log-variance), and the baselines use that
whole 2D-vector as the feature, so their actor and critic MLPs see an input as
wide as LFA's x_t = [mu_t, zhat_t].

Envs are seeded as LFA's (`run.seeds.train_env_seed`), and evaluation runs on LFA's
evaluation seeds, so the baselines and LFA see the same episodes.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax import envs as envs_lib
from lfa_jax import hardware
from lfa_jax.rl import frozen
from lfa_jax.errors import UsageError
from lfa_jax.run import evaluation
from lfa_jax.nets import networks as nets
from lfa_jax.data import framestack
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.envs.vector import VectorEnv


# What `lfa_jax.run.export.LoadedPolicy` and `lfa_jax.run.evaluate` call for a frame-stack baseline (each
# baseline module binds its own `act_deterministic`): the greedy policy, no video.
EVAL_POLICIES = ("greedy",)


def check_evaluation(algo: str, policy: str, video) -> None:
  """Raises UsageError for what a baseline cannot evaluate: a video (no VAE) or a sampled policy."""
  if video:
    raise UsageError(f"--video shows VAE reconstructions; algo {algo!r} has no VAE")
  if policy not in EVAL_POLICIES:
    raise UsageError("--policy sample is for LFA agents; the baselines evaluate their greedy policy")


def evaluate_saved(act_deterministic, saved, seeds: Sequence[int], max_steps: int = 100_000, video=None,
                   seed_set: str = "explicit", policy: str = "greedy") -> dict:
  """Deterministic returns of `saved` (an `export.LoadedPolicy`: config, params, source) on `seeds`, as a
  summary dict."""
  config = saved.config
  check_evaluation(config.algo, policy, video)
  spec = nets.ActionSpec.from_space(envs_lib.action_space_of(config))
  returns = framestack.evaluate_stacked(act_deterministic, saved.params, envs_lib.make_env_fn(config), seeds,
                                        int(config.env.frame_stack), spec, max_steps=max_steps)
  return {"env": config.env_name, "algo": config.algo, "source": saved.source, "seed_set": seed_set,
          "seeds": [int(s) for s in seeds], "returns": [float(r) for r in returns], "mean": float(np.mean(returns)),
          "std": float(np.std(returns)), "min": float(np.min(returns)), "max": float(np.max(returns)),
          "episodes": len(seeds)}


def summary_label(summary: dict) -> str:
  """How the printed evaluation line names what was evaluated: the algo."""
  return summary["algo"]


def stack_obs_shape(config) -> tuple:
  """[H, W, k * C] of this config's stacked observations."""
  info = envs_lib.env_info(config.env_name, **envs_lib.env_options(config))
  return framestack.stacked_shape(info.obs_shape, int(config.env.frame_stack))


def encoder_module(config, obs_shape) -> nets.Encoder:
  net = config.net
  channels = tuple(int(c) for c in net.channels)
  stride = 2 ** len(channels)
  if len(obs_shape) != 3 or obs_shape[0] != obs_shape[1] or obs_shape[0] % stride:
    raise ValueError(f"stacked observations must be [H, H, C] with H divisible by {stride}, got {obs_shape}")
  return nets.Encoder(channels, int(net.latent_dim), net.conv_impl,
                      jnp.dtype(hardware.resolve_compute_dtype(net.compute_dtype)))


def features(encoder: nets.Encoder, enc_params, obs: jax.Array, input_norm: str) -> jax.Array:
  """u8 [B, H, W, k*C] (or float in [0, 1]) -> the encoder's 2D-wide head output [B, 2D].

  The stack is scaled to [0, 1] and normalised as LFA's encoder input is (`nets.normalize_input`
  under `net.input_norm`): with 'frame' each of the k frames' channels is standardised on its own,
  since they are the stack's channels; 'none' is pixels / 255.
  """
  x = obs.astype(jnp.float32) / 255.0 if obs.dtype == jnp.uint8 else obs.astype(jnp.float32)
  mu, logvar = encoder.apply({"params": enc_params}, nets.normalize_input(x, input_norm))
  return jnp.concatenate([mu, logvar], axis=-1)


def tree_size(tree) -> int:
  return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(tree))) if tree is not None else 0


class StackSeed:
  """One seed's vector envs, frame stacks, episode statistics and numpy Generator."""

  def __init__(self, config):
    self.config = config
    self.seed = int(config.seed)
    t = config.train
    self.k = int(config.env.frame_stack)
    self.eval_env_fn = envs_lib.make_env_fn(config)
    env_fns = [functools.partial(self.eval_env_fn, seeds_lib.train_env_seed(config, i)) for i in range(t.num_envs)]
    self.vec = VectorEnv(env_fns, t.env_workers, restart_seed=self.seed)
    self.action_spec = nets.ActionSpec.from_space(self.vec.single_action_space)
    self.obs_shape = framestack.stacked_shape(self.vec.obs_shape, self.k)
    self.stacker = framestack.FrameStacker(t.num_envs, self.vec.obs_shape, self.k)
    self.rng = seeds_lib.host_rng(self.seed)
    self.ep_return = np.zeros(t.num_envs)
    self.ep_length = np.zeros(t.num_envs, np.int64)
    self.episodes: list[tuple] = []  # finished since the last `take_episodes`
    self.obs = None
    self.stacks = None

  def reset(self) -> np.ndarray:
    """The envs' first frames (at the start and on resume: an episode cut by a stop is not counted)."""
    self.obs = self.vec.reset()
    self.stacks = self.stacker.reset(self.obs)
    return self.obs

  def random_actions(self, n: int) -> np.ndarray:
    """n uniform actions in the policy's form (discrete: indices 0..size-1; `env_step` shifts them)."""
    spec = self.action_spec
    if spec.discrete:
      return self.rng.integers(spec.size, size=n).astype(np.int32)
    return self.rng.uniform(np.asarray(spec.low), np.asarray(spec.high), (n, spec.size)).astype(np.float32)

  def env_step(self, actions: np.ndarray):
    """Steps the envs on policy actions (`ActionSpec.to_env`: continuous clipped to the bounds,
    discrete shifted by the space's start); updates the stacks and episode statistics.

    Returns (StepResult, final stacks where an episode ended).
    """
    res = self.vec.step(self.action_spec.to_env(actions))
    done = res.terminated | res.truncated
    final = self.stacker.final(res.final_obs)
    self.ep_return += res.reward
    self.ep_length += 1
    for i in np.flatnonzero(done | res.crashed):
      if done[i]:
        self.episodes.append((float(self.ep_return[i]), int(self.ep_length[i])))
      self.ep_return[i], self.ep_length[i] = 0.0, 0
    self.stacks = self.stacker.step(res.obs, done | res.crashed)
    self.obs = res.obs
    return res, final

  def take_episodes(self) -> list:
    out, self.episodes = self.episodes, []
    return out

  def evaluate(self, act_deterministic, params, seed_set: str = "select") -> np.ndarray:
    return framestack.evaluate_stacked(
        act_deterministic, params, self.eval_env_fn, evaluation.env_seeds(self.config, seed_set), self.k,
        self.action_spec)

  def close(self) -> None:
    self.vec.close()


def make_seeds(configs: Sequence) -> list[StackSeed]:
  """A StackSeed per config; closes the ones built if one fails."""
  out = []
  try:
    for c in configs:
      out.append(StackSeed(c))
  except BaseException:
    for s in out:
      s.close()
    raise
  return out


class StackSteps(seeds_lib.SeedSteps):
  """A frame-stack agent's one update step over the seed axis, the config frozen into it (`frozen.freeze_config`)."""

  def __init__(self, n: int, seed_exec: str, update_step, config):
    super().__init__(n, seed_exec)
    cfg = frozen.freeze_config(config)
    self.update = self.step(lambda s, b: update_step(s, b, cfg))


class StackAgent:
  """What both frame-stack agents are in the training loop (`lfa_jax.run.loop.Agent`): one stage,
  `train`, of `iteration` steps; each seed's `StackSeed`; greedy evaluation on the stacks.

  A subclass sets `algo`, `build(config, obs_shape, action_space)`, `update_step(state, batch,
  frozen_config)` and `act_deterministic(params, stacks)`, and implements `iteration`.
  """

  algo = ""
  STAGE = "train"
  # Whether training cannot resume from a checkpoint without the agent's replay (loop.Stage).
  REPLAY_REQUIRED = False

  def __init__(self, config, seeds: Sequence[int], seed_exec: str):
    if config.algo != self.algo:
      raise ValueError(f"the {self.algo} agent trains algo {self.algo!r}, the config says {config.algo!r}")
    self.config = config
    self.configs = [seeds_lib.seed_config(config, s) for s in seeds]
    self.n = len(self.configs)
    self.steps = StackSteps(self.n, seed_exec, type(self).update_step, config)
    self.runs = make_seeds(self.configs)
    self.host = {"iterations": 0}

  def init_state(self):
    run = self.runs[0]
    state = seeds_lib.stack([type(self).build(c, run.obs_shape, run.vec.single_action_space) for c in self.configs])
    for r in self.runs:
      self.on_reset(r, r.reset())
    return state

  def on_reset(self, run: StackSeed, first_obs: np.ndarray) -> None:
    """Called with each seed's first frames."""

  def stages(self) -> list:
    t = self.config.train
    return [loop.Stage(self.STAGE, self.iteration, lambda steps: steps >= t.total_steps,
                       save_every=int(self.config.log.checkpoint_every), evaluates=True,
                       replay_required=self.REPLAY_REQUIRED)]

  def iteration(self, state, env_steps: int):
    raise NotImplementedError

  def params(self, state) -> list:
    return seeds_lib.unstack(state.params, self.n)

  def evaluate(self, state, seed_set: str = "select") -> list[np.ndarray]:
    act = type(self).act_deterministic
    return [run.evaluate(act, p, seed_set) for run, p in zip(self.runs, self.params(state))]

  def on_evaluate(self, state, env_steps: int) -> list[dict]:
    return [{} for _ in self.runs]

  def state_dict(self) -> dict:
    return {"shared": dict(self.host), "per_seed": [{"rng": r.rng.bit_generator.state} for r in self.runs]}

  def load_state_dict(self, state: dict) -> None:
    self.host.update(state["shared"])
    for run, h in zip(self.runs, state["per_seed"]):
      run.rng.bit_generator.state = h["rng"]

  def replay_state(self):
    return None

  def load_replay_state(self, replays) -> None:
    pass

  def regenerate_replay(self, env_steps: int):
    return None

  def close(self) -> None:
    for run in self.runs:
      run.close()
