"""Pure-function networks of the Latent Field Agent.

Every network is a flax module hidden behind a pure function over explicit
params: `encode(params, obs)`, `decode(params, z)`, `predict(params, z, a)`,
`policy(params, x)`, `value(params, x)`. `init` builds all of them at once and
returns one `Params` pytree with a field per component; the static
architecture (`NetSpec`) rides along as a non-pytree field, so the functions
need nothing but the params.

Shapes: observations [B, 96, 96, C] (uint8 in [0, 255] or float in [0, 1]),
latents [B, D], policy inputs [B, 2D] (joint, rnn_pred) or [B, D] (nodp),
continuous actions [B, A] float, discrete actions [B] int.

Variant rnn_pred swaps the feedforward predictor for a stack of LSTM cells
(`LSTMPredictor`, params under the same `predictor` field). Its recurrent state
is one flat array, the carry [B, spec.carry_dim] = [c_1, h_1, ..., c_L, h_L],
so the host actor can thread it per environment like prev_mu. `predict_step`
advances it by one (z_t, a_t); `predict_sequence` runs it along replay
sequences with resets at episode starts.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping, NamedTuple, Optional, Sequence

import flax.linen as nn
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from lfa_jax import config as config_lib
from lfa_jax import hardware
from lfa_jax.nets.layers import ConvDown, ConvUp

# log(2 pi), the normalising constant of a Gaussian log-density (also the SAC and VAE likelihoods).
LOG_2PI = float(np.log(2 * np.pi))
# LSTM layers of the rnn_pred predictor (a 2-layer LSTM).
LSTM_LAYERS = 2


@dataclasses.dataclass(frozen=True)
class ActionSpec:
  """What the policy emits and the envs execute.

  `kind` 'continuous': a Box of `size` with bounds `low`, `high`; actions float32 [size].
  `kind` 'discrete': `size` choices; actions int32 indices 0..size-1, which the env
  receives as index + `start` (a gym Discrete space's start).
  `to_env` turns policy actions into the env's, `from_env` the env's into the policy's, and
  `clip` gives the executed action in the policy's form; every place that steps an env or reads
  its actions goes through them, so a space with another `start` works everywhere.
  """
  kind: str
  size: int
  low: Optional[tuple] = None
  high: Optional[tuple] = None
  start: int = 0

  def __post_init__(self):
    if self.kind not in ("continuous", "discrete"):
      raise ValueError(f"unknown action kind {self.kind!r}; expected 'continuous' or 'discrete'")
    if self.size < 1:
      raise ValueError(f"action size must be >= 1, got {self.size}")

  @property
  def discrete(self) -> bool:
    return self.kind == "discrete"

  @property
  def shape(self) -> tuple:
    """The shape of one action: () discrete, (size,) continuous."""
    return () if self.discrete else (self.size,)

  @property
  def dtype(self) -> np.dtype:
    """The dtype actions are stored in: int32 discrete, float32 continuous."""
    return np.dtype(np.int32) if self.discrete else np.dtype(np.float32)

  def clip(self, action) -> np.ndarray:
    """Policy actions as executed, in the policy's own form (what `advance`, the predictor and
    the replays see): continuous clipped to the bounds, float32; discrete indices unchanged, int32."""
    action = np.asarray(action)
    if self.discrete:
      return action.astype(np.int32)
    return np.clip(action, np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)).astype(np.float32)

  def to_env(self, action):
    """Policy actions -> what the env's `step` takes: discrete indices shifted by `start`, continuous
    clipped to the bounds. A single discrete action (0-d) comes back as a Python int, which every
    gym Discrete space accepts whatever its dtype; a batch as int64 (a VectorEnv's form)."""
    action = self.clip(action)
    if not self.discrete:
      return action
    shifted = action.astype(np.int64) + self.start
    return int(shifted) if shifted.ndim == 0 else shifted

  def from_env(self, env_action) -> np.ndarray:
    """What the env executes (an action space's `sample()`, say) -> the policy's form: discrete
    int32 indices 0..size-1 (the env's action minus `start`), continuous float32. The inverse of `to_env`."""
    env_action = np.asarray(env_action)
    if not self.discrete:
      return env_action.astype(np.float32)
    index = env_action.astype(np.int64) - self.start
    if np.any((index < 0) | (index >= self.size)):
      raise ValueError(f"env action {env_action.tolist()} is outside Discrete({self.size}, start={self.start})")
    return index.astype(np.int32)

  @classmethod
  def from_space(cls, space: gym.Space) -> "ActionSpec":
    """The spec of a Discrete space or a 1-D Box with finite bounds; raises for anything else."""
    if isinstance(space, gym.spaces.Discrete):
      return cls("discrete", int(space.n), start=int(space.start))
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
      if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise ValueError(f"continuous actions need finite Box bounds, got {space}")
      return cls("continuous", int(space.shape[0]), tuple(map(float, space.low)), tuple(map(float, space.high)))
    raise TypeError(f"unsupported action space {space}; expected Discrete(n) or a 1-D Box")


class ActOutput(NamedTuple):
  """What an act function returns for n observations.

  action int32 [n] | float32 [n, A], as sampled (continuous: before clipping to the
  bounds); logp f32 [n], its log-density under the behaviour distribution; value f32 [n],
  V of the observation. LFA's act function also returns mu and zhat f32 [n, D] (the
  latent and its estimate fed to the policy) and, for rnn_pred, carry f32 [n, carry_dim]
  (the LSTM carry after the step); None where an act function has no such output.
  """
  action: Any
  logp: Any = None
  value: Any = None
  mu: Any = None
  zhat: Any = None
  carry: Any = None


@dataclasses.dataclass(frozen=True)
class NetSpec:
  """Static architecture; hashable, so it can sit in a pytree's treedef."""
  obs_shape: tuple
  action: ActionSpec
  conv_impl: str  # `layers.IMPLS`; every config sets net.conv_impl
  latent_dim: int = 32
  channels: tuple = (32, 64, 128, 256)
  hidden: int = 256
  compute_dtype: str = "float32"
  use_predictor: bool = True
  q_head: bool = False
  init_log_std: float = -0.5
  init_action_mean: tuple = ()  # initial Gaussian mean per action dimension (the actor's output bias); () = zeros
  recurrent: bool = False  # rnn_pred: the predictor is an LSTM stack
  lstm_hidden: int = 256
  lstm_layers: int = LSTM_LAYERS
  input_norm: str = "none"  # 'frame': the encoder sees each frame standardised per channel
  pred_residual: bool = False  # the feedforward predictor outputs z_t + MLP(z_t, a_t)

  @property
  def dtype(self):
    return jnp.dtype(self.compute_dtype)

  @property
  def policy_input_dim(self) -> int:
    return 2 * self.latent_dim if self.use_predictor else self.latent_dim

  @property
  def carry_dim(self) -> int:
    """Width of the flat LSTM carry [c_1, h_1, ..., c_L, h_L]; 0 without an LSTM predictor."""
    return 2 * self.lstm_layers * self.lstm_hidden if self.recurrent else 0

  @property
  def action_dim(self) -> int:
    """Width of the action vector fed to the predictor and the Q head."""
    return self.action.size


@struct.dataclass
class Params:
  encoder: Any
  decoder: Any
  predictor: Any
  actor: Any
  critic: Any
  q: Any
  spec: NetSpec = struct.field(pytree_node=False)


@struct.dataclass
class PolicyDist:
  """Gaussian (loc = mean, log_std) or categorical (loc = logits, log_std unused)."""
  loc: jax.Array
  log_std: jax.Array
  discrete: bool = struct.field(pytree_node=False)


# ----------------------------------------------------------------------------- modules


class Encoder(nn.Module):
  channels: Sequence[int]
  latent_dim: int
  impl: str
  dtype: Any

  @nn.compact
  def __call__(self, x):
    for c in self.channels:
      x = nn.relu(ConvDown(c, self.impl, self.dtype)(x))
    x = x.reshape(x.shape[0], -1)
    out = nn.Dense(2 * self.latent_dim, dtype=self.dtype)(x).astype(jnp.float32)
    mu, logvar = jnp.split(out, 2, axis=-1)
    return mu, logvar


class Decoder(nn.Module):
  """Mirror of the encoder; returns logits [B, H, W, C] (sigmoid gives the image)."""
  channels: Sequence[int]
  out_channels: int
  base: int  # spatial side after the encoder, 6 for 96x96 input
  impl: str
  dtype: Any

  @nn.compact
  def __call__(self, z):
    top = self.channels[-1]
    x = nn.relu(nn.Dense(self.base * self.base * top, dtype=self.dtype)(z))
    x = x.reshape(z.shape[0], self.base, self.base, top)
    for c in list(self.channels[-2::-1]):
      x = nn.relu(ConvUp(c, self.impl, self.dtype)(x))
    return ConvUp(self.out_channels, self.impl, self.dtype)(x).astype(jnp.float32)


class MLP(nn.Module):
  hidden: int
  out: int
  out_scale: float = 1.0
  out_bias: tuple = ()  # initial bias of the output layer, one value per output; () = zeros

  @nn.compact
  def __call__(self, x):
    x = nn.relu(nn.Dense(self.hidden)(x))
    x = nn.relu(nn.Dense(self.hidden)(x))
    bias = (lambda key, shape, dtype=jnp.float32: jnp.asarray(self.out_bias, dtype).reshape(shape)) \
        if self.out_bias else nn.initializers.zeros_init()
    return nn.Dense(self.out, kernel_init=nn.initializers.variance_scaling(self.out_scale, "fan_avg", "uniform"),
                    bias_init=bias)(x)


class Actor(nn.Module):
  """Policy head: (loc [B, A], log_std [A]) for a Gaussian, (logits [B, n], 0) for a categorical.

  The loc layer's kernel starts near 0 (scale 0.01), so the initial mean is `init_mean`
  (zeros when empty) in every state.
  """
  hidden: int
  action: ActionSpec
  init_log_std: float
  init_mean: tuple = ()

  @nn.compact
  def __call__(self, x):
    loc = MLP(self.hidden, self.action.size, out_scale=0.01, out_bias=self.init_mean)(x)
    if self.action.discrete:
      return loc, jnp.zeros((), jnp.float32)
    log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action.size,))
    return loc, log_std


class LSTMPredictor(nn.Module):
  """rnn_pred: `layers` LSTM cells over [z_t, a_t], then a Dense head to the estimate of z_{t+1}.

  carry [B, 2 * layers * hidden] holds (c, h) of each layer, flat; returns (new carry, estimate [B, out]).
  """
  hidden: int
  layers: int
  out: int

  @nn.compact
  def __call__(self, carry, x):
    parts = jnp.split(carry, 2 * self.layers, axis=-1)
    new = []
    for i in range(self.layers):
      (c, h), x = nn.OptimizedLSTMCell(self.hidden, name=f"lstm_{i}")((parts[2 * i], parts[2 * i + 1]), x)
      new += [c, h]
    return jnp.concatenate(new, axis=-1), nn.Dense(self.out, name="head")(x)


def modules(spec: NetSpec) -> dict:
  """The flax module of each component of `spec` (encoder, decoder, predictor, actor, critic, q)."""
  side = spec.obs_shape[0] // 2 ** len(spec.channels)
  return dict(
      encoder=Encoder(spec.channels, spec.latent_dim, spec.conv_impl, spec.dtype),
      decoder=Decoder(spec.channels, spec.obs_shape[-1], side, spec.conv_impl, spec.dtype),
      predictor=(LSTMPredictor(spec.lstm_hidden, spec.lstm_layers, spec.latent_dim) if spec.recurrent
                 else MLP(spec.hidden, spec.latent_dim)),
      actor=Actor(spec.hidden, spec.action, spec.init_log_std, spec.init_action_mean),
      critic=MLP(spec.hidden, 1),
      q=MLP(spec.hidden, 1),
  )


# ----------------------------------------------------------------------------- construction


def make_spec(obs_shape: Sequence[int], action_spec: ActionSpec | gym.Space, config: Mapping[str, Any]) -> NetSpec:
  """Builds the static architecture from the experiment config (see `lfa_jax.config`)."""
  config_lib.validate(config)
  if not isinstance(action_spec, ActionSpec):
    action_spec = ActionSpec.from_space(action_spec)
  obs_shape = tuple(int(s) for s in obs_shape)
  net = config["net"]
  channels = tuple(int(c) for c in net["channels"])
  stride = 2 ** len(channels)
  if len(obs_shape) != 3 or obs_shape[0] != obs_shape[1] or obs_shape[0] % stride or obs_shape[2] not in (1, 3):
    raise ValueError(
        f"observation shape must be (H, H, C) with C in (1, 3) and H divisible by {stride}, e.g. (96, 96, 1); "
        f"got {obs_shape}")
  return NetSpec(
      obs_shape=obs_shape,
      action=action_spec,
      latent_dim=int(net["latent_dim"]),
      channels=channels,
      hidden=int(net["hidden"]),
      conv_impl=net["conv_impl"],
      compute_dtype=hardware.resolve_compute_dtype(net["compute_dtype"]),  # 'auto' here only outside the training loop
      use_predictor=config["variant"] != "nodp",
      q_head=bool(net["q_head"]),
      init_log_std=float(net["init_log_std"]),
      init_action_mean=init_action_mean(net, action_spec),
      recurrent=config["variant"] == "rnn_pred",
      lstm_hidden=int(net["lstm_hidden"]),
      input_norm=net["input_norm"],
      pred_residual=bool(net["pred_residual"]),
  )


def init_action_mean(net: Mapping[str, Any], action_spec: ActionSpec) -> tuple:
  """`net.init_action_mean` checked against the action space: () or one float per continuous dimension."""
  mean = tuple(float(v) for v in net["init_action_mean"])
  if mean and (action_spec.discrete or len(mean) != action_spec.size):
    raise ValueError(
        f"net.init_action_mean {mean} must be empty or give one value per dimension of a continuous action; "
        f"the action space is {action_spec.kind} of size {action_spec.size}")
  return mean


def carry_dim(config: Mapping[str, Any]) -> int:
  """`NetSpec.carry_dim` of an experiment config, for code that runs before the networks exist (the actor)."""
  return 2 * LSTM_LAYERS * int(config["net"]["lstm_hidden"]) if config["variant"] == "rnn_pred" else 0


@functools.partial(jax.jit, static_argnums=1)
def init_from_spec(key: jax.Array, spec: NetSpec) -> Params:
  """One jit for all initialisers: eager init would compile one small program per kernel shape."""
  m = modules(spec)
  k_enc, k_dec, k_pred, k_act, k_crit, k_q = jax.random.split(key, 6)
  obs = jnp.zeros((1, *spec.obs_shape), jnp.float32)
  z = jnp.zeros((1, spec.latent_dim), jnp.float32)
  x = jnp.zeros((1, spec.policy_input_dim), jnp.float32)
  a = jnp.zeros((1, spec.action_dim), jnp.float32)
  pred_args = (initial_carry(spec, 1),) if spec.recurrent else ()
  return Params(
      encoder=m["encoder"].init(k_enc, obs)["params"],
      decoder=m["decoder"].init(k_dec, z)["params"],
      predictor=(m["predictor"].init(k_pred, *pred_args, jnp.concatenate([z, a], -1))["params"]
                 if spec.use_predictor else None),
      actor=m["actor"].init(k_act, x)["params"],
      critic=m["critic"].init(k_crit, x)["params"],
      q=m["q"].init(k_q, jnp.concatenate([x, a], -1))["params"] if spec.q_head else None,
      spec=spec,
  )


def init(key: jax.Array, obs_shape: Sequence[int], action_spec: ActionSpec | gym.Space,
         config: Mapping[str, Any]) -> Params:
  """All networks' params in one pytree. `config` is an experiment config (`lfa_jax.config`)."""
  return init_from_spec(key, make_spec(obs_shape, action_spec, config))


# ----------------------------------------------------------------------------- apply functions


def preprocess(obs: jax.Array, spec: NetSpec) -> jax.Array:
  """uint8 [0, 255] or float [0, 1] observations [B, H, W, C] -> float32 [0, 1]."""
  if obs.ndim != 4 or tuple(obs.shape[1:]) != spec.obs_shape:
    raise ValueError(f"observations must have shape [B, {', '.join(map(str, spec.obs_shape))}], got {obs.shape}")
  if obs.dtype == jnp.uint8:
    return obs.astype(jnp.float32) / 255.0
  return obs.astype(jnp.float32)


# Floor of a frame's std in `standardize_frames`, in [0, 1] pixel units: a flat frame stays near 0.
FRAME_STD_FLOOR = 0.01


def standardize_frames(x: jax.Array) -> jax.Array:
  """[B, H, W, C] in [0, 1] -> each frame's channels shifted to mean 0 and scaled to std 1.

  Raw frames are dim and low in contrast (a Take Cover frame: mean 0.31, std 0.05), which
  leaves a ReLU encoder with many units that never fire; standardised, they spread around 0.
  """
  mean = jnp.mean(x, axis=(1, 2), keepdims=True)
  std = jnp.std(x, axis=(1, 2), keepdims=True)
  return (x - mean) / jnp.maximum(std, FRAME_STD_FLOOR)


def normalize_input(x: jax.Array, input_norm: str) -> jax.Array:
  """[B, H, W, C] in [0, 1] -> what the encoder's first conv reads under `net.input_norm`:
  'frame' standardises each channel of each frame (`standardize_frames`), 'none' leaves x as is.
  The frame-stack baselines call it on their k-frame stacks too, whose channels are the frames'."""
  if input_norm == "frame":
    return standardize_frames(x)
  if input_norm != "none":
    raise ValueError(f"input_norm must be 'none' or 'frame', got {input_norm!r}")
  return x


def encoder_input(obs: jax.Array, spec: NetSpec) -> jax.Array:
  """What the encoder's first conv reads: `preprocess`, then the spec's input normalisation."""
  return normalize_input(preprocess(obs, spec), spec.input_norm)


def encode(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
  """[B, H, W, C] -> (mu [B, D], logvar [B, D])."""
  spec = params.spec
  return modules(spec)["encoder"].apply({"params": params.encoder}, encoder_input(obs, spec))


def decode_logits(params: Params, z: jax.Array) -> jax.Array:
  """[B, D] -> pixel logits [B, H, W, C]."""
  return modules(params.spec)["decoder"].apply({"params": params.decoder}, z)


def decode(params: Params, z: jax.Array) -> jax.Array:
  """[B, D] -> image in [0, 1], [B, H, W, C]."""
  return jax.nn.sigmoid(decode_logits(params, z))


def action_vector(action: jax.Array, spec: NetSpec) -> jax.Array:
  """Actions as predictor / Q inputs: one-hot [B, n] for discrete, float [B, A] for continuous."""
  if spec.action.discrete:
    if action.ndim != 1:
      raise ValueError(f"discrete actions must have shape [B], got {action.shape}")
    return jax.nn.one_hot(action, spec.action.size, dtype=jnp.float32)
  if action.ndim != 2 or action.shape[-1] != spec.action.size:
    raise ValueError(f"continuous actions must have shape [B, {spec.action.size}], got {action.shape}")
  return action.astype(jnp.float32)


def predict(params: Params, z: jax.Array, action: jax.Array) -> jax.Array:
  """P(z_t, a_t) -> estimate of z_{t+1}, [B, D]; with `spec.pred_residual`, z_t + MLP(z_t, a_t)."""
  spec = params.spec
  if not spec.use_predictor:
    raise ValueError("this agent has no predictor (variant 'nodp')")
  if spec.recurrent:
    raise ValueError("variant 'rnn_pred' has an LSTM predictor; use predict_step or predict_sequence")
  inp = jnp.concatenate([z, action_vector(action, spec)], axis=-1)
  out = modules(spec)["predictor"].apply({"params": params.predictor}, inp)
  return z + out if spec.pred_residual else out


def initial_carry(spec: NetSpec, batch: int) -> jax.Array:
  """The LSTM carry at an episode start: zeros [B, carry_dim]."""
  return jnp.zeros((batch, spec.carry_dim), jnp.float32)


def predict_step(params: Params, carry: jax.Array, z: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
  """rnn_pred: one LSTM step on (z_t, a_t); carry [B, carry_dim] -> (new carry, estimate of z_{t+1} [B, D])."""
  spec = params.spec
  if not spec.recurrent:
    raise ValueError("predict_step is for the LSTM predictor of variant 'rnn_pred'; use predict")
  if carry.shape != (z.shape[0], spec.carry_dim):
    raise ValueError(f"carry must have shape [B, {spec.carry_dim}] = {(z.shape[0], spec.carry_dim)}, got {carry.shape}")
  inp = jnp.concatenate([z, action_vector(action, spec)], axis=-1)
  return modules(spec)["predictor"].apply({"params": params.predictor}, carry, inp)


def predict_sequence(params: Params, z: jax.Array, actions: jax.Array, reset: jax.Array) -> jax.Array:
  """rnn_pred along sequences: z [B, T, D]; actions [B, T] or [B, T, A]; reset bool [B, T].

  The carry starts at zero and is zeroed again before step t wherever reset[:, t], so a
  new episode inside a sequence never sees the previous one. Returns the estimates of
  z_{t+1} [B, T, D], each from (z_<=t, a_<=t) since the last reset (one `lax.scan` over T).
  """
  spec = params.spec
  if z.ndim != 3 or reset.shape != z.shape[:2]:
    raise ValueError(f"z must be [B, T, D] and reset [B, T]; got {z.shape} and {reset.shape}")
  time_major = lambda a: jnp.swapaxes(a, 0, 1)

  def step(carry, xs):
    z_t, a_t, reset_t = xs
    carry = jnp.where(reset_t[:, None], jnp.zeros_like(carry), carry)
    return predict_step(params, carry, z_t, a_t)

  _, preds = jax.lax.scan(step, initial_carry(spec, z.shape[0]),
                          (time_major(z), time_major(actions), time_major(reset.astype(bool))))
  return time_major(preds)


def policy_input(spec: NetSpec, mu: jax.Array, zhat: jax.Array) -> jax.Array:
  """x_t = [mu_t, zhat_t] (LFA) or mu_t alone (nodp)."""
  return jnp.concatenate([mu, zhat], axis=-1) if spec.use_predictor else mu


def policy(params: Params, x: jax.Array) -> PolicyDist:
  spec = params.spec
  loc, log_std = modules(spec)["actor"].apply({"params": params.actor}, x)
  return PolicyDist(loc, log_std, spec.action.discrete)


def value(params: Params, x: jax.Array) -> jax.Array:
  """V(x) [B]."""
  return modules(params.spec)["critic"].apply({"params": params.critic}, x)[..., 0]


def q_value(params: Params, x: jax.Array, action: jax.Array) -> jax.Array:
  """Optional Q(x, a) [B]; only with `net.q_head`."""
  spec = params.spec
  if not spec.q_head:
    raise ValueError("this agent has no Q head; set net.q_head=True")
  inp = jnp.concatenate([x, action_vector(action, spec)], axis=-1)
  return modules(spec)["q"].apply({"params": params.q}, inp)[..., 0]


# ----------------------------------------------------------------------------- distributions


def sample(dist: PolicyDist, key: jax.Array) -> jax.Array:
  if dist.discrete:
    return jax.random.categorical(key, dist.loc).astype(jnp.int32)
  log_std = jnp.broadcast_to(dist.log_std, dist.loc.shape)  # [A] -> [B, A]: explicit, rank promotion raises
  return dist.loc + jnp.exp(log_std) * jax.random.normal(key, dist.loc.shape)


def log_prob(dist: PolicyDist, action: jax.Array, noise_std: jax.Array | float | None = None) -> jax.Array:
  """Log-density [B]. Continuous with `noise_std` (a scalar or [B]): that of N(loc, std^2 + noise_std^2),
  the policy's sample plus N(0, noise_std^2) exploration noise. Discrete ignores `noise_std`.
  """
  if dist.discrete:
    logp = jax.nn.log_softmax(dist.loc)
    return jnp.take_along_axis(logp, action[:, None].astype(jnp.int32), axis=-1)[:, 0]
  log_std = jnp.broadcast_to(dist.log_std, dist.loc.shape)
  if noise_std is not None:
    noise = jnp.asarray(noise_std, jnp.float32)
    noise = noise[:, None] if noise.ndim == 1 else noise  # [B] -> [B, 1]
    log_std = 0.5 * jnp.log(jnp.exp(2.0 * log_std) + noise ** 2)
  z = (action - dist.loc) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * LOG_2PI, axis=-1)


def entropy(dist: PolicyDist) -> jax.Array:
  """[B]."""
  if dist.discrete:
    logp = jax.nn.log_softmax(dist.loc)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
  return jnp.broadcast_to(jnp.sum(dist.log_std + 0.5 * (1.0 + LOG_2PI)), dist.loc.shape[:1])


def mode(dist: PolicyDist) -> jax.Array:
  """Deterministic action: arg-max or the mean."""
  if dist.discrete:
    return jnp.argmax(dist.loc, axis=-1).astype(jnp.int32)
  return dist.loc


def param_counts(params: Params) -> dict[str, int]:
  counts = {}
  for name in ("encoder", "decoder", "predictor", "actor", "critic", "q"):
    tree = getattr(params, name)
    counts[name] = int(sum(np.size(x) for x in jax.tree_util.tree_leaves(tree))) if tree is not None else 0
  counts["total"] = sum(counts.values())
  return counts
