"""Actor throughput against raw vector-env throughput, with the learner disabled.

  python bin/bench_actor.py [--envs takecover,carracing] [--num_envs 8] [--workers 0,1]
                            [--steps 1024] [--rollout_len 32] [--act auto|real|standin]

For each environment and worker count it prints
  raw      VectorEnv steps/s under uniform random actions (no acting function),
  actor    Actor steps/s in sync mode with the jitted acting function, for 1 and
           2 env groups (2: act on one half while the workers step the other;
           with workers=0 the envs step on a background thread),
  pipe     the pipelined actor's steps/s with nobody training,
and actor / raw ratios, with the share of the actor's wall time spent in
act_fn, blocked on the workers, and busy inside env.step. The acting function is lfa_jax.agents.learner.make_act_fn with
freshly initialised networks when it exists, else a stand-in of the same
encoder cost; a "null" act_fn (random actions, no network) is run as well, so
the actor's own overhead shows apart from the network's cost. Environments
missing from lfa_jax.envs are skipped.
"""

import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from lfa_jax import cli
from lfa_jax.nets import networks as nets
from lfa_jax.agents.actor import Actor, to_env_actions
from lfa_jax.nets.networks import ActOutput
from lfa_jax.envs.vector import VectorEnv

LATENT = 32

_ENVS = flags.DEFINE_list("envs", ["takecover", "carracing"], "Environments, comma-separated.")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 8, "Envs per vector env.")
_WORKERS = flags.DEFINE_list("workers", ["0", "1"], "Worker process counts to measure, comma-separated.")
_STEPS = flags.DEFINE_integer("steps", 1024, "Env steps per measurement (CarRacing: a fourth).")
_ROLLOUT_LEN = flags.DEFINE_integer("rollout_len", 32, "Steps per rollout.")
_REPEATS = flags.DEFINE_integer("repeats", 2, "Interleaved rounds; the best of each is kept.")
_ACT = flags.DEFINE_enum("act", "auto", ["auto", "real", "standin"], "Acting function: the learner's, or a stand-in.")
_NO_PIPELINED = flags.DEFINE_bool("no_pipelined", False, "Skip the pipelined measurement.")
_NO_NULL = flags.DEFINE_bool("no_null", False, "Skip the null act_fn (actor overhead) runs.")
_CONV_IMPL = flags.DEFINE_string("conv_impl", None, "net.conv_impl of the real act_fn (default: the config's).")
_COMPUTE_DTYPE = flags.DEFINE_string("compute_dtype", None, "net.compute_dtype of the real act_fn, e.g. bfloat16.")


def standin_act_fn(obs_shape, action_space, key):
  """A jitted act_fn with the encoder's conv stack (32..256, k4 s2) and 2x256 MLP heads."""
  spec = nets.ActionSpec.from_space(action_space)
  out_dim = spec.size
  keys = iter(jax.random.split(key, 16))
  convs, cin = [], obs_shape[-1]
  for cout in (32, 64, 128, 256):
    convs.append(jax.random.normal(next(keys), (4, 4, cin, cout)) * (2 / (16 * cin)) ** 0.5)
    cin = cout
  side = obs_shape[0] // 16
  dense = lambda i, o: jax.random.normal(next(keys), (i, o)) * (1 / i) ** 0.5
  params = {"convs": convs, "mu": dense(side * side * 256, LATENT), "h": dense(2 * LATENT, 256),
            "h2": dense(256, 256), "pi": dense(256, out_dim), "v": dense(256, 1),
            "pred": dense(LATENT + (out_dim if not spec.discrete else 1), LATENT)}

  @jax.jit
  def act_fn(params, obs, prev_mu, prev_action, is_first, noise_scale, key):
    x = obs.astype(jnp.float32) / 255.0
    for w in params["convs"]:
      x = jax.nn.relu(jax.lax.conv_general_dilated(x, w, (2, 2), ((1, 1), (1, 1)),
                                                   dimension_numbers=("NHWC", "HWIO", "NHWC")))
    mu = x.reshape(x.shape[0], -1) @ params["mu"]
    a_in = prev_action if not spec.discrete else prev_action[:, None].astype(jnp.float32)
    zhat = jnp.where(is_first[:, None], mu, jnp.concatenate([prev_mu, a_in], -1) @ params["pred"])
    h = jax.nn.relu(jax.nn.relu(jnp.concatenate([mu, zhat], -1) @ params["h"]) @ params["h2"])
    logits, value = h @ params["pi"], (h @ params["v"])[:, 0]
    if not spec.discrete:
      action = logits + noise_scale * jax.random.normal(key, logits.shape)
      logp = -0.5 * jnp.sum((action - logits) ** 2, -1)
    else:
      action = jax.random.categorical(key, logits).astype(jnp.int32)
      logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
    return ActOutput(action, logp, value, mu, zhat)

  return act_fn, params, "stand-in (conv 32-64-128-256 + 2x256 MLPs)"


def null_act_fn(obs_shape, action_space, key):
  """A jitted act_fn that costs next to nothing: measures the actor's own overhead."""
  spec = nets.ActionSpec.from_space(action_space)

  @jax.jit
  def act_fn(params, obs, prev_mu, prev_action, is_first, noise_scale, key):
    n = obs.shape[0]
    if not spec.discrete:
      action = jax.random.uniform(key, (n, *spec.shape), minval=jnp.asarray(spec.low), maxval=jnp.asarray(spec.high))
    else:
      action = jax.random.randint(key, (n,), 0, spec.size).astype(jnp.int32)
    zeros = jnp.zeros(n)
    return ActOutput(action, zeros, zeros, prev_mu, prev_mu)

  return act_fn, {}, "null (random actions, no network)"


NET_OVERRIDES = {}  # net.* fields set from the command line (--conv_impl, --compute_dtype)


def real_act_fn(obs_shape, action_space, key):
  """lfa_jax.agents.learner.make_act_fn with freshly initialised networks, if the learner is there."""
  from lfa_jax import config as config_lib
  from lfa_jax.agents import learner
  from lfa_jax.nets import networks as nets
  config = config_lib.default_config()
  config.net.update(NET_OVERRIDES)
  params = nets.init(key, obs_shape, nets.ActionSpec.from_space(action_space), config)
  return learner.make_act_fn(), params, f"lfa_jax.agents.learner.make_act_fn ({config.net.conv_impl}, {config.net.compute_dtype})"


def pick_act_fn(obs_shape, action_space, key, want: str):
  if want in ("auto", "real"):
    try:
      from lfa_jax.agents import learner
      if hasattr(learner, "make_act_fn"):
        return real_act_fn(obs_shape, action_space, key)
    except Exception as e:  # noqa: BLE001 - fall back, but say why
      if want == "real":
        raise
      print(f"  (real act_fn unavailable: {type(e).__name__}: {e}; using the stand-in)")
  return standin_act_fn(obs_shape, action_space, key)


def bench_raw(env_fns, workers: int, steps: int, seed: int) -> float:
  """VectorEnv steps/s (all envs, counted per env step) under uniform random actions."""
  with VectorEnv(env_fns, workers) as vec:
    spec, rng = nets.ActionSpec.from_space(vec.single_action_space), np.random.default_rng(seed)
    n = vec.num_envs

    def random_actions():
      if not spec.discrete:
        return rng.uniform(np.asarray(spec.low), np.asarray(spec.high), (n, *spec.shape)).astype(np.float32)
      return rng.integers(0, spec.size, n).astype(np.int32)

    vec.reset()
    for _ in range(max(2, steps // (10 * n))):  # warm up
      vec.step(to_env_actions(spec, random_actions()))
    iters = max(1, steps // n)
    start = time.perf_counter()
    for _ in range(iters):
      vec.step(to_env_actions(spec, random_actions()))
    return iters * n / (time.perf_counter() - start)


def bench_actor(env_fns, act_fn, params, workers: int, groups: int, mode: str, steps: int,
                rollout_len: int) -> tuple[float, dict]:
  """Actor steps/s with the jitted act_fn and no learner; and the time split of the last rollout."""
  n = len(env_fns)
  rollouts = max(1, steps // (n * rollout_len))
  with Actor(env_fns, act_fn, rollout_len, num_workers=workers, env_groups=groups, mode=mode,
             latent_dim=LATENT, seed=0) as actor:
    key, noise = jax.random.PRNGKey(0), np.float32(0.1)
    if mode == "sync":
      actor.collect(params, noise, key)  # compiles
      start = time.perf_counter()
      for k in range(rollouts):
        r = actor.collect(params, noise, jax.random.fold_in(key, k))
    else:
      actor.update_params(params, noise, key)
      actor.get()
      start = time.perf_counter()
      for k in range(rollouts):
        actor.update_params(params, noise, jax.random.fold_in(key, k))
        r = actor.get()
    rate = rollouts * n * rollout_len / (time.perf_counter() - start)
  t = r.timing
  return rate, {"env": float(t.env_s) / float(t.wall_s), "act": float(t.act_s) / float(t.wall_s),
                "sim": float(t.sim_s) / float(t.wall_s)}


def time_act_fn(act_fn, params, obs_shape, action_space, batch: int, repeats: int = 50) -> float:
  """Milliseconds per act_fn call at `batch`, results fetched to the host."""
  spec = nets.ActionSpec.from_space(action_space)
  obs = np.zeros((batch, *obs_shape), np.uint8)
  prev_mu = np.zeros((batch, LATENT), np.float32)
  prev_a = np.zeros((batch, *spec.shape), spec.dtype)
  first, noise, key = np.zeros(batch, bool), np.float32(0.1), jax.random.PRNGKey(0)
  jax.device_get(act_fn(params, obs, prev_mu, prev_a, first, noise, key))
  start = time.perf_counter()
  for _ in range(repeats):
    jax.device_get(act_fn(params, obs, prev_mu, prev_a, first, noise, key))
  return 1000 * (time.perf_counter() - start) / repeats


def measure(env_names, num_envs: int, worker_counts, steps_per: int, rollout_len: int, repeats: int, act: str,
            pipelined: bool, null: bool) -> None:
  """Prints raw, actor and pipelined steps/s per environment and worker count (module docstring)."""
  print("$ python " + " ".join(sys.argv))
  from lfa_jax import hardware
  print("\n".join(hardware.header_lines()))
  print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
  try:
    from lfa_jax import envs
  except ImportError as e:
    print(f"lfa_jax.envs is not importable ({e}); nothing to measure")
    return
  for name in env_names:
    env_fns = [functools.partial(envs.make_env, name, seed=s) for s in range(num_envs)]
    try:
      probe = env_fns[0]()
    except Exception as e:  # noqa: BLE001 - a missing simulator skips that env
      print(f"{name}: skipped ({type(e).__name__}: {e})")
      continue
    obs_shape, space = probe.observation_space.shape, probe.action_space
    probe.close()
    steps = steps_per if name != "carracing" else max(steps_per // 4, num_envs * rollout_len)
    act_fns = {"net": pick_act_fn(obs_shape, space, jax.random.PRNGKey(0), act)}
    if null:
      act_fns["null"] = null_act_fn(obs_shape, space, jax.random.PRNGKey(0))
    half = num_envs // 2
    print(f"\n{name}: N={num_envs} envs, obs {obs_shape}, actions {space}, ~{steps} steps a measurement")
    for label, (act_fn, params, what) in act_fns.items():
      print(f"  act_fn {label} = {what}: {time_act_fn(act_fn, params, obs_shape, space, num_envs):.2f} ms "
            f"at batch {num_envs}, {time_act_fn(act_fn, params, obs_shape, space, half):.2f} ms at batch {half}")
    modes = [("sync", 1), ("sync", 2)] + ([] if not pipelined else [("pipelined", 2)])
    for workers in worker_counts:
      configs = [("raw", None, None)] + [(label, mode, groups) for label in act_fns for mode, groups in modes
                                         if num_envs % groups == 0]
      best = {}
      for _ in range(repeats):  # interleaved, so a burst of load hits every config alike
        for label, mode, groups in configs:
          if label == "raw":
            result = (bench_raw(env_fns, workers, steps, seed=0), None)
          else:
            act_fn, params, _ = act_fns[label]
            result = bench_actor(env_fns, act_fn, params, workers, groups, mode, steps, rollout_len)
          key = (label, mode, groups)
          if key not in best or result[0] > best[key][0]:
            best[key] = result
      raw = best[("raw", None, None)][0]
      print(f"  workers={workers}: raw {raw:.0f} steps/s")
      for (label, mode, groups), (rate, split) in best.items():
        if label == "raw":
          continue
        print(f"    act_fn {label:4s} {mode:9s} G={groups}: {rate:6.0f} steps/s = {rate / raw:4.0%} of raw "
              f"(act {split['act']:.0%}, env wait {split['env']:.0%}, workers busy {split['sim']:.0%} of wall)",
              flush=True)
  print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  NET_OVERRIDES.update({k: v for k, v in (("conv_impl", _CONV_IMPL.value), ("compute_dtype", _COMPUTE_DTYPE.value))
                        if v})
  measure(_ENVS.value, _NUM_ENVS.value, cli.int_list(_WORKERS), _STEPS.value, _ROLLOUT_LEN.value, _REPEATS.value,
          _ACT.value, not _NO_PIPELINED.value, not _NO_NULL.value)
  return 0


if __name__ == "__main__":
  cli.run(main)
