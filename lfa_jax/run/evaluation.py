"""Deterministic evaluation: K episodes on separately seeded environments, stepped as one batch.

Evaluation seeds come in three disjoint sets per run (seed s, eval.seed_offset O), each for
one purpose (docs/protocol.md):
  'select': s * 1000 + O + j, j < eval.episodes, the in-training evaluations that choose
            the best checkpoint (every algorithm);
  'dev':    s * 1000 + O + 500_000 + j, where every tuning decision is made and
            `bin/evaluate.py`'s default. These are the seeds that were called 'report' before
            the 'dev' set existed, so an evaluation file that says 'report' without
            `SEED_SET_VERSION` holds dev episodes (`recorded_seed_set`);
  'report': s * 1000 + O + 2_000_000 + j, fresh seeds for the final figure of a frozen preset
            only; nothing is ever chosen by looking at them.
All lie between the training seeds (s * 1000 + i) and the health seeds (`lfa_jax.agents.lfa_health`).
"""

from __future__ import annotations

from typing import Any, Callable, MutableMapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax.errors import ConfigError
from lfa_jax.nets import networks as nets

SEED_SETS = ("select", "dev", "report")
# Where each set starts above s * 1000 + O. A set holds at most MAX_EPISODES seeds, so the three never overlap
# within a run. Runs s and t can share an episode seed only when 1000 * |s - t| comes within an episode count of
# the distance between two shifts (training seeds about 500, 1,500 or 2,000 apart); the protocol's seeds are not.
SEED_SET_SHIFTS = {"select": 0, "dev": 500_000, "report": 2_000_000}
MAX_EPISODES = 500_000
# Written into evaluation files since the 'dev' set exists (with seed_set); files without it predate it.
SEED_SET_VERSION = 2
# The name the 'dev' seeds had in evaluation files written before SEED_SET_VERSION.
LEGACY_DEV_NAME = "report"


def env_seeds(config, seed_set: str, episodes: int | None = None) -> list[int]:
  """The env seeds of `seed_set` ('select', 'dev' or 'report') of a run, `episodes` of them (default eval.episodes)."""
  if seed_set not in SEED_SETS:
    raise ConfigError(f"unknown evaluation seed set {seed_set!r}; expected one of {SEED_SETS}")
  episodes = int(config.eval.episodes if episodes is None else episodes)
  if not 1 <= episodes <= MAX_EPISODES:
    raise ConfigError(f"an evaluation seed set holds 1 to {MAX_EPISODES} episodes, got {episodes}")
  base = int(config.seed) * 1000 + int(config.eval.seed_offset) + SEED_SET_SHIFTS[seed_set]
  return [base + j for j in range(episodes)]


def recorded_seed_set(doc: dict) -> str:
  """The episode set of an evaluation file (`doc`, as bin/evaluate.py writes it) under today's names.

  A file written before the 'dev' set existed (no seed_set_version) and labelled 'report' holds
  what are now the 'dev' seeds; every other label is read as written ('select', 'explicit', ...).
  """
  label = doc.get("seed_set")
  if doc.get("seed_set_version") is None and label == LEGACY_DEV_NAME:
    return "dev"
  return label


class LatentPolicy:
  """LFA's policy for `run_episodes`: encode, predict zhat from the last latent and action, act.

  `act_fn` is `learner.make_act_fn(deterministic=True)` (the greedy policy), or
  `deterministic=False` to sample the policy, with the step's key folded from `key`
  (without exploration noise). With an LSTM predictor (rnn_pred) the carry is threaded
  through act_fn like prev_mu.
  """

  def __init__(self, params: nets.Params, act_fn, key: jax.Array | None = None):
    self.params, self.act_fn = params, act_fn
    self.key = jax.random.PRNGKey(0) if key is None else key  # the greedy policy ignores it
    spec = params.spec
    self.spec = spec
    self.action_spec = spec.action

  def start(self, obs: np.ndarray):
    k, spec = len(obs), self.spec
    prev_action = jnp.zeros((k,) if spec.action.discrete else (k, spec.action.size),
                            jnp.int32 if spec.action.discrete else jnp.float32)
    carry = {"carry": nets.initial_carry(spec, k)} if spec.recurrent else {}
    return jnp.zeros((k, spec.latent_dim), jnp.float32), prev_action, np.ones(k, bool), carry

  def act(self, state, obs: np.ndarray, t: int):
    prev_mu, prev_action, is_first, carry = state
    out = self.act_fn(self.params, obs, prev_mu, prev_action, is_first, jnp.float32(0.0),
                      jax.random.fold_in(self.key, t), **carry)
    return np.asarray(out.action), out

  def advance(self, state, out, actions: np.ndarray, obs: np.ndarray):
    """The next step's inputs: this step's latent, the action as executed (clipped), the LSTM carry."""
    carry = {"carry": out.carry} if self.spec.recurrent else {}
    return out.mu, actions, np.zeros(len(obs), bool), carry


class RandomPolicy:
  """A uniformly random policy for `run_episodes` (the floor every agent is read against).

  Discrete actions uniform over the actions; continuous ones uniform in the action bounds.
  Its Generator is seeded with `seed`, so the same seeds give the same episodes.
  """

  def __init__(self, action_spec: nets.ActionSpec, seed: int = 0):
    self.spec = self.action_spec = action_spec
    self.rng = np.random.default_rng(int(seed))

  def start(self, obs: np.ndarray):
    return None

  def act(self, state, obs: np.ndarray, t: int):
    n, spec = len(obs), self.spec
    if spec.discrete:
      actions = self.rng.integers(spec.size, size=n).astype(np.int32)
    else:
      actions = self.rng.uniform(np.asarray(spec.low), np.asarray(spec.high), (n, spec.size)).astype(np.float32)
    return actions, actions

  def advance(self, state, out, actions: np.ndarray, obs: np.ndarray):
    return None


def run_episodes(policy, env_fn: Callable[[int], object], seeds: Sequence[int], max_steps: int = 100_000,
                 on_frame: Callable | None = None) -> np.ndarray:
  """Runs one episode per seed with `policy`; returns the returns [K]. The one evaluator of every agent.

  `policy` has `start(obs[K]) -> state`, `act(state, obs, t) -> (actions[K], out)`,
  `advance(state, out, actions, obs) -> state` and `action_spec` (`nets.ActionSpec`): `act`'s
  actions are in the policy's form (discrete: indices 0..n-1); `advance` sees them as executed
  (`ActionSpec.clip`) and the env gets `ActionSpec.to_env` of them (index + the space's start,
  continuous clipped to the bounds). `env_fn(seed)`
  builds an environment. All episodes step together (one act call a step, batch K);
  finished ones are masked. `on_frame(k, obs, out)` is called for episode 0 at each step
  (for videos).
  """
  envs = [env_fn(int(s)) for s in seeds]
  k = len(envs)
  try:
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)])
    returns = np.zeros(k, np.float64)
    done = np.zeros(k, bool)
    state = policy.start(obs)
    for t in range(max_steps):
      actions, out = policy.act(state, obs, t)
      actions = policy.action_spec.clip(actions)
      if on_frame is not None and not done[0]:
        on_frame(0, obs[0], jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out))
      for i, env in enumerate(envs):
        if done[i]:
          continue
        o, r, term, trunc, _ = env.step(policy.action_spec.to_env(actions[i]))
        returns[i] += r
        obs[i] = o
        done[i] = term or trunc
      if done.all():
        break
      state = policy.advance(state, out, actions, obs)
    return returns
  finally:
    for env in envs:
      env.close()


def episode_key(seeds: Sequence[int]) -> jax.Array:
  """The sampled policy's key for a set of episodes: fixed by the first episode seed (0 for none)."""
  return jax.random.PRNGKey(int(seeds[0]) if len(seeds) else 0)


def evaluate(params: nets.Params, env_fn: Callable[[int], object], seeds: Sequence[int], act_fn,
             max_steps: int = 100_000, on_frame: Callable | None = None, key: jax.Array | None = None) -> np.ndarray:
  """Returns [K] of LFA's policy (`LatentPolicy(params, act_fn, key)`), one episode per seed (`run_episodes`)."""
  return run_episodes(LatentPolicy(params, act_fn, key), env_fn, seeds, max_steps, on_frame)


def record(host: MutableMapping[str, Any], writer, step: int, returns: Sequence[float], wall_s: float) -> float:
  """Books one evaluation of a run: host['last_eval'] and host['best_eval'], and the eval/* metrics at `step`.

  The training loop books every evaluation of every algorithm through this, so
  their metrics.jsonl and best-checkpoint bookkeeping agree. Returns the mean return.
  """
  returns = np.asarray(returns, np.float64)
  mean = float(np.mean(returns))
  host["last_eval"] = mean
  if host.get("best_eval") is None or mean > host["best_eval"]:
    host["best_eval"] = mean
  writer.write(step, {"eval/return_mean": mean, "eval/return_std": float(np.std(returns)),
                      "eval/return_min": float(np.min(returns)), "eval/return_max": float(np.max(returns)),
                      "wall_s": wall_s})
  return mean
