"""Shared pytest fixtures: small configs, params and batches, compile counting.

XLA CPU compiles are the slow part of this suite (a 96x96 representation step
takes about a minute to compile), so update-step tests use `small_config()`:
16x16 observations, channels (8, 16), latent 8, hidden 32, float32 compute.
The networks accept any square side divisible by 2 ** len(channels).

Params and learners that are expensive to build are session-scoped; every
update step donates its state, so tests build states from `fresh_state`, which
copies the shared params into new buffers first.

Rank promotion is set to raise for the whole suite: an implicit [A] against
[B, A] broadcast is an error here, so the code must spell broadcasts out.
XLA compiles at backend optimisation level 0 (see below; LFA_TEST_XLA_OPT=1
turns that off), and every compiled executable goes to a persistent cache shared
by the pytest workers and the `bin/` processes the tests start, for this pytest
run only (LFA_TEST_XLA_CACHE=0 turns that off).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile

# Compile time, not run time, is what these tests spend: LLVM at -O0 halves it
# (the suite's wall time on 2 shared cores drops from ~200 s to ~90 s). Set
# before jax starts its backend; LFA_TEST_XLA_OPT=1 keeps XLA's default level.
_OPT_FLAG = "--xla_backend_optimization_level"
if os.environ.get("LFA_TEST_XLA_OPT", "0") != "1" and _OPT_FLAG not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {_OPT_FLAG}=0").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

# Many tests compile the same programs: each new Learner jits its own closures, and each
# `bin/train.py` a test starts compiles the smoke config again. A persistent compilation
# cache turns those into cache reads (a repeated smoke run takes 22 s of CPU instead of 56 s).
# The first process to import this file (pytest, or xdist's controller) makes the directory
# and removes it at the end; the workers and the child processes inherit it through the
# environment. A cache hit still fires jax's backend-compile event, so the compile counting
# below is unchanged. A size limit makes jax lock each read and write with `filelock`, so no
# process reads an entry another one is still writing.
_XLA_CACHE_VAR = "LFA_TEST_XLA_CACHE"
_OWN_XLA_CACHE = None
if os.environ.get(_XLA_CACHE_VAR) != "0":
  if not os.environ.get(_XLA_CACHE_VAR):
    _OWN_XLA_CACHE = os.environ[_XLA_CACHE_VAR] = tempfile.mkdtemp(prefix="lfa-jax-test-xla-cache-")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_XLA_CACHE_VAR]
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(8 << 30)
  jax.config.update("jax_compilation_cache_dir", os.environ[_XLA_CACHE_VAR])
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_compilation_cache_max_size", 8 << 30)

from lfa_jax import config as config_lib  # noqa: E402  (after the rank-promotion switch)
from lfa_jax.agents import learner as learner_lib  # noqa: E402
from lfa_jax.data import batches as batch_types  # noqa: E402  (a fixture is called batches)
from lfa_jax.nets import networks as nets  # noqa: E402
from lfa_jax.rl import rollout as rollout_lib  # noqa: E402


def pytest_unconfigure(config):
  """Remove the compilation cache this process made (xdist's workers leave it to the controller)."""
  del config
  if _OWN_XLA_CACHE:
    shutil.rmtree(_OWN_XLA_CACHE, ignore_errors=True)


SMALL_OBS = (16, 16, 1)
DISCRETE = nets.ActionSpec("discrete", 3)
CONTINUOUS = nets.ActionSpec("continuous", 2, (-1.0, -1.0), (1.0, 1.0))
ACTION_SPECS = {"discrete": DISCRETE, "continuous": CONTINUOUS}

# Sizes shared by the small batches below.
REP_BATCH = 8
POLICY_BATCH = 8
ROLLOUT_T = 8
ROLLOUT_N = 4


def small_config(**net_overrides) -> ml_collections.ConfigDict:
  """The default config shrunk so a representation step compiles in seconds, with a faster learning rate."""
  cfg = config_lib.default_config()
  cfg.net.channels = (8, 16)
  cfg.net.latent_dim = 8
  cfg.net.hidden = 32
  cfg.net.compute_dtype = "float32"
  cfg.train.rep_batch = REP_BATCH
  cfg.train.policy_batch = POLICY_BATCH
  cfg.train.num_envs = ROLLOUT_N
  cfg.train.rollout_len = ROLLOUT_T
  cfg.train.minibatch = 16
  cfg.train.ppo_epochs = 2
  # Ten times the paper's 3e-4, so a 20-step learning check on a fixed batch has a clear margin.
  cfg.optim.lr = 3e-3
  for key, value in net_overrides.items():
    cfg.net[key] = value
  return cfg


@pytest.fixture
def config() -> ml_collections.ConfigDict:
  """A fresh small config (function-scoped, so a test may edit it)."""
  return small_config()


@pytest.fixture
def make_config():
  """make_config(**net_overrides) -> a fresh small config."""
  return small_config


@pytest.fixture
def optimised_env() -> dict:
  """The environment for a child process, without the suite's XLA optimisation level 0.

  A learning run spends its time running steps, not compiling them, and runs about a quarter faster
  at XLA's default optimisation level (the rest of the suite is the other way round).
  """
  flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_OPT_FLAG))
  return dict(os.environ, XLA_FLAGS=flags, PYTHONUNBUFFERED="1")


@pytest.fixture
def action_specs() -> dict[str, nets.ActionSpec]:
  """{'discrete': 3 choices, 'continuous': Box(-1, 1, (2,))} as ActionSpecs."""
  return dict(ACTION_SPECS)


@pytest.fixture
def small_obs_shape() -> tuple:
  return SMALL_OBS


def _init(kind: str, **net_overrides) -> nets.Params:
  return nets.init(jax.random.PRNGKey(0), SMALL_OBS, ACTION_SPECS[kind], small_config(**net_overrides))


@pytest.fixture(scope="session")
def small_params() -> dict[str, nets.Params]:
  """Small params with the Q head, keyed by action kind ('discrete', 'continuous'). Do not donate these."""
  return {kind: _init(kind, q_head=True) for kind in ACTION_SPECS}


@pytest.fixture(scope="session")
def learners() -> dict[str, learner_lib.Learner]:
  """One `Learner` per action kind over `small_config(q_head=True)`; shared so each step compiles once."""
  return {kind: learner_lib.Learner(small_config(q_head=True)) for kind in ACTION_SPECS}


def _host_copy(tree):
  return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), tree)


@pytest.fixture
def host_copy():
  """host_copy(tree) -> a numpy snapshot of a pytree, safe to keep across a donating call."""
  return _host_copy


@pytest.fixture
def fresh_state(small_params):
  """fresh_state(kind, seed=1) -> a TrainState over new copies of `small_params[kind]`."""
  def make(kind: str, seed: int = 1) -> learner_lib.TrainState:
    params = jax.tree_util.tree_map(jnp.asarray, _host_copy(small_params[kind]))
    return learner_lib.init_state(jax.random.PRNGKey(seed), params, small_config(q_head=True))
  return make


# ----------------------------------------------------------------------------- batches


class Batches:
  """Random batches of the shapes the small learners compile for, from one numpy Generator."""

  obs_shape = SMALL_OBS

  def __init__(self, rng: np.random.Generator):
    self.rng = rng

  def obs(self, size: int, obs_shape: tuple = SMALL_OBS) -> np.ndarray:
    return self.rng.integers(0, 256, (size, *obs_shape)).astype(np.uint8)

  def actions(self, spec: nets.ActionSpec, shape: tuple) -> np.ndarray:
    """int32 `shape` for discrete, float32 `shape + (A,)` in [-1, 1] for continuous."""
    if spec.discrete:
      return self.rng.integers(0, spec.size, shape).astype(np.int32)
    return self.rng.uniform(-1.0, 1.0, shape + (spec.size,)).astype(np.float32)

  def normal(self, *shape: int, offset: float = 0.0) -> np.ndarray:
    return (self.rng.normal(size=shape) + offset).astype(np.float32)

  def rep(self, spec: nets.ActionSpec, size: int = REP_BATCH) -> batch_types.RepBatch:
    """uint8 replay pairs [size, 16, 16, 1]; the last pair is masked (it straddles an episode end)."""
    mask = np.ones(size, np.float32)
    mask[-1] = 0.0
    return batch_types.RepBatch(self.obs(size), self.actions(spec, (size,)), self.obs(size), mask)

  def policy(self, spec: nets.ActionSpec, size: int = POLICY_BATCH, latent_dim: int = 8) -> batch_types.PolicyObsBatch:
    """Rollout samples for the policy term of the representation loss."""
    return batch_types.PolicyObsBatch(
        obs=self.obs(size), zhat=self.normal(size, latent_dim), actions=self.actions(spec, (size,)),
        logp=self.normal(size, offset=-1.0), advantages=self.normal(size), returns=self.normal(size))

  def rollout(self, spec: nets.ActionSpec, t: int = ROLLOUT_T, n: int = ROLLOUT_N,
              x_dim: int = 16) -> rollout_lib.PPORollout:
    """Time-major [t, n] rollout with some episode ends (discount 0) inside it."""
    discounts = np.where(self.rng.uniform(size=(t, n)) < 0.2, 0.0, 0.99).astype(np.float32)
    discounts[t // 2, 0] = 0.0
    return rollout_lib.PPORollout(
        x=self.normal(t, n, x_dim), actions=self.actions(spec, (t, n)), logp=self.normal(t, n, offset=-1.0),
        values=self.normal(t, n), rewards=self.normal(t, n), discounts=discounts, last_value=self.normal(n))


@pytest.fixture
def batches() -> Batches:
  """Seeded random batches (a new Generator(0) per test)."""
  return Batches(np.random.default_rng(0))


# ----------------------------------------------------------------------------- compile counting

BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


class CompileCounter:
  """Records XLA backend compilations and jaxpr traces (jax.monitoring duration events) while registered."""

  def __init__(self):
    self.names: list[str] = []   # functions compiled by XLA
    self.traced: list[str] = []  # functions traced to a jaxpr (a retrace without a compile is possible)

  @property
  def count(self) -> int:
    return len(self.names)

  def __call__(self, event: str, duration: float, **kwargs) -> None:
    del duration
    if event == BACKEND_COMPILE_EVENT:
      self.names.append(str(kwargs.get("fun_name")))
    elif event == TRACE_EVENT:
      self.traced.append(str(kwargs.get("fun_name")))


@pytest.fixture
def count_compiles():
  """A context manager factory: `with count_compiles() as c: ...` then `c.count`, `c.names`."""
  @contextlib.contextmanager
  def counting():
    counter = CompileCounter()
    jax.monitoring.register_event_duration_secs_listener(counter)
    try:
      yield counter
    finally:
      jax.monitoring.unregister_event_duration_listener(counter)
  return counting
