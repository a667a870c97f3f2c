"""The seed axis: S runs of one config trained in lockstep, their train states stacked on a leading axis.

Every algorithm keeps one train state for all its seeds, with a leading seed axis
[S, ...] on every array (S = 1 for a single run). `over_seeds(step, n, seed_exec)`
turns a single-seed update step into one over that axis:

* 'vmap': `jax.vmap` over the seed axis (the usual win on a GPU);
* 'map':  `lax.map` over it (a loop inside the jit; one compile, no batched convs);
* 'loop': one jit of the single-seed step, called per seed (what S separate runs
  compile), with one jitted unstack before and one stack after;
* 'auto': 'loop' on the CPU backend, 'vmap' elsewhere. On XLA CPU a vmapped conv
  net lowers to batched / grouped convolutions, slower than sequential calls
  (`bin/bench_seeds.py` measures all three; figures in docs/performance.md).

All three compute the same function of each seed's state and batch, so seed s of a
stacked run evolves as a run of seed s alone does. Each step takes an `active` mask
bool[S]: an inactive seed keeps its state unchanged.

The host-side streams of a seed are fixed here too: its training envs' seeds, its
numpy Generator (replay sampling, random actions) and its acting keys.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lfa_jax.config import SEED_EXECS
from lfa_jax.errors import UsageError

# Offsets that keep a seed's host Generator and acting keys apart from its network-init key.
_HOST_RNG_OFFSET = 7919
_ACTOR_KEY_OFFSET = 104729


def resolve_seed_exec(seed_exec: str, backend: Optional[str] = None) -> str:
  """'auto' -> 'loop' on CPU, 'vmap' on an accelerator; other names are checked and returned."""
  if seed_exec == "auto":
    backend = backend or jax.default_backend()
    return "loop" if backend == "cpu" else "vmap"
  if seed_exec not in SEED_EXECS:
    raise UsageError(f"seed_exec must be one of {SEED_EXECS} or 'auto', got {seed_exec!r}")
  return seed_exec


def check_seeds(seeds: Sequence[Any]) -> list[int]:
  """The seeds as ints; raises on none, on a non-integer and on a duplicate."""
  if not len(seeds):
    raise UsageError("need at least one seed")
  out = []
  for s in seeds:
    try:
      out.append(int(str(s).strip()))
    except ValueError:
      raise UsageError(f"seed {s!r} is not an integer") from None
  dupes = sorted({s for s in out if out.count(s) > 1})
  if dupes:
    raise UsageError(f"duplicate seed(s) {dupes} in {out}: each seed must appear once")
  return out


def seed_config(config, seed: int):
  """A copy of `config` with `seed` set (the config of one seed's run)."""
  c = config.copy_and_resolve_references() if hasattr(config, "copy_and_resolve_references") else config.copy()
  with c.unlocked() if hasattr(c, "unlocked") else contextlib.nullcontext():
    c.seed = int(seed)
  return c


# ----------------------------------------------------------------------------- a seed's streams


def train_env_seed(config, i: int) -> int:
  """The seed of training env i of a run."""
  return int(config.seed) * 1000 + i


def host_rng(seed: int) -> np.random.Generator:
  """A run's numpy Generator: replay batches, epoch orders, random actions, policy-term samples."""
  return np.random.default_rng(int(seed) + _HOST_RNG_OFFSET)


def actor_key(seed: int, i: int) -> jax.Array:
  """The acting key of a run's i-th rollout (or iteration)."""
  return jax.random.fold_in(jax.random.PRNGKey(int(seed) + _ACTOR_KEY_OFFSET), int(i))


# ----------------------------------------------------------------------------- stacking


def stack(trees: Sequence[Any]):
  """[tree_0, ..., tree_{S-1}] -> one tree with a leading seed axis (static fields from tree_0)."""
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def index(tree, i: int):
  """Seed i of a stacked tree."""
  return jax.tree_util.tree_map(lambda a: a[i], tree)


def np_stack(trees: Sequence[Any]):
  """Host-side stack of per-seed numpy batches."""
  return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)


@functools.lru_cache(maxsize=None)
def _unstacker(n: int):
  return jax.jit(lambda tree: [index(tree, i) for i in range(n)])


_stacker = jax.jit(lambda trees: stack(trees))


def unstack(tree, n: int) -> list:
  """A stacked tree as n per-seed trees, in one dispatch."""
  return _unstacker(n)(tree)


# ----------------------------------------------------------------------------- steps over seeds


def _masked(step):
  """step(state, *args) -> (state, *outs), with the new state kept only where `active`."""
  def run(state, active, *args):
    new, *outs = step(state, *args)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
    return (new, *outs)
  return run


def over_seeds(step: Callable, n: int, seed_exec: str) -> Callable:
  """`step(state, *args) -> (state, *outs)` of one seed as `f(states, active, *args) -> (states, *outs)`.

  states, args and outs carry a leading seed axis of size n; `active` is bool[n]. The
  states are donated. An argument may be None (the same None for every seed).
  """
  seed_exec = resolve_seed_exec(seed_exec)
  if seed_exec == "vmap":
    return jax.jit(jax.vmap(_masked(step)), donate_argnums=0)
  if seed_exec == "map":
    masked = _masked(step)
    return jax.jit(lambda states, active, *args: jax.lax.map(lambda xs: masked(*xs), (states, active, *args)),
                   donate_argnums=0)
  single = jax.jit(step, donate_argnums=0)  # what a run of one seed compiles

  def loop(states, active, *args):
    per_seed = unstack(states, n)
    del states  # the unstacked copies replace it
    arg_seeds = [unstack(a, n) if a is not None else [None] * n for a in args]
    outs = [None] * n
    active = np.asarray(active)
    for i in range(n):
      if active[i]:
        per_seed[i], *outs[i] = single(per_seed[i], *(a[i] for a in arg_seeds))
    ref = next(o for o in outs if o is not None)
    outs = [o if o is not None else jax.tree_util.tree_map(jnp.zeros_like, ref) for o in outs]
    return (_stacker(per_seed), *_stacker([tuple(o) for o in outs]))
  return loop


class SeedStep:
  """One single-seed step over the seed axis (`over_seeds`): `step(states, *args, active=None)`.

  `active` bool[n] (None: every seed) picks the seeds that step; the others keep their state.
  """

  def __init__(self, fn: Callable, n: int, seed_exec: str):
    self.n = int(n)
    self._over_seeds = over_seeds(fn, self.n, seed_exec)

  def __call__(self, states, *args, active=None):
    return self._over_seeds(states, active_mask(self.n, active), *args)


def active_mask(n: int, active=None) -> np.ndarray:
  """`active` as bool[n]; None is every seed. Raises ValueError on another shape."""
  if active is None:
    return np.ones(n, bool)
  active = np.asarray(active, bool)
  if active.shape != (n,):
    raise ValueError(f"active must be bool[{n}], got shape {active.shape}")
  return active


class SeedSteps:
  """An agent's update steps over the seed axis. An agent subclasses it and sets each of its steps
  as an attribute, `self.update = self.step(fn)` (a `SeedStep` of the single-seed `fn`)."""

  def __init__(self, n: int, seed_exec: str):
    self.n = int(n)
    self.seed_exec = resolve_seed_exec(seed_exec)

  def step(self, fn: Callable) -> SeedStep:
    """`fn(state, *args) -> (state, *outs)` of one seed as a step over this agent's seeds."""
    return SeedStep(fn, self.n, self.seed_exec)

  def active(self, active=None) -> np.ndarray:
    return active_mask(self.n, active)
