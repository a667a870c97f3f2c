#!/usr/bin/env python
"""Learner speed on this machine, every implementation path side by side in one run.

  python bin/bench_learner.py                      # C = 1 and 3, all paths
  python bin/bench_learner.py --channels 1 --paths matmul-f32,matmul-bf16 --repeats 5
  python bin/bench_learner.py --plan --config configs/experiment.py:takecover,cpu --set train.rep_every=100

The first lines name the CPU, its bf16-relevant flags, and say so when bf16 is not native
(then the bf16 paths are emulated). With --plan it runs the run-length planner of
bin/plan.py (`lfa_jax.run.bench.print_plan`) for --config instead of the path table.

Prints ms per `representation_update` (batch 256 replay pairs + `--policy_batch`
rollout samples for the policy term) per path with the ratio to the naive flax
path, ms per `ppo_update` on a 2048-step rollout, ms per acting call at batch 1
and 8, and the compute-bound ceiling in env steps/s at a given cadence
(`--rep_every`, the paper's 100 by default): rep_every / (rep_ms + ppo_ms *
rep_every / 2048 + act_ms(8) * rep_every / 8) * 1000.
Timings are medians over repeats after one warm-up call (compile excluded).
"""

import sys
import time

import jax
import numpy as np
from absl import app, flags

from lfa_jax import agents
from lfa_jax.errors import UsageError
from lfa_jax.run import bench
from lfa_jax import cli
from lfa_jax import config as config_lib
from lfa_jax import hardware
from lfa_jax.agents import learner as learner_lib
from lfa_jax.data import batches
from lfa_jax.rl import rollout as rollout_lib
from lfa_jax.nets import networks as nets

PATHS = {  # name -> (conv_impl, compute_dtype)
    "flax-f32": ("flax", "float32"),
    "matmul-f32": ("matmul", "float32"),
    "matmul-bf16": ("matmul", "bfloat16"),
    "gemm-f32": ("gemm", "float32"),
    "gemm-bf16": ("gemm", "bfloat16"),
}

_CHANNELS = flags.DEFINE_list("channels", ["1", "3"], "Observation channels to measure.")
_PATHS = flags.DEFINE_list("paths", list(PATHS), f"Implementation paths, of {', '.join(PATHS)}.")
_POLICY_BATCH = flags.DEFINE_integer("policy_batch", 256, "Rollout samples of the policy term.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed calls per measurement (median), after a warm-up.")
_REP_EVERY = flags.DEFINE_integer("rep_every", 100, "Env steps per representation update, for the ceiling.")
_PLAN = flags.DEFINE_bool("plan", False, "Plan --config's run on this machine (bin/plan.py) instead.")
_CONFIG = cli.define_config_flag(required=False)
_SET = flags.DEFINE_multi_string("set", [], "--plan: config override KEY=VALUE, repeatable.")
_NO_ENVS = flags.DEFINE_bool("no_envs", False, "--plan: skip the env measurements.")
_EVAL_LEN = flags.DEFINE_float("eval_len", None, "--plan: agent steps per evaluation episode.")


def _median_ms(fn, repeats):
  fn()  # compile + warm up
  times = []
  for _ in range(repeats):
    tick = time.perf_counter()
    fn()
    times.append(time.perf_counter() - tick)
  return 1000 * float(np.median(times))


def _setup(channels, path, policy_batch, discrete=True):
  cfg = config_lib.default_config()
  cfg.net.conv_impl, cfg.net.compute_dtype = PATHS[path]
  spec = nets.ActionSpec("discrete", 2) if discrete else nets.ActionSpec("continuous", 3, (-1, 0, 0), (1, 1, 1))
  params = nets.init(jax.random.PRNGKey(0), (96, 96, channels), spec, cfg)
  state = learner_lib.init_state(jax.random.PRNGKey(1), params, cfg)
  return cfg, learner_lib.Learner(cfg), state


def _batches(channels, policy_batch, rng, d=32):
  obs = rng.integers(0, 256, (256, 96, 96, channels), dtype=np.uint8)
  rep = batches.RepBatch(obs, rng.integers(0, 2, 256).astype(np.int32),
                        rng.integers(0, 256, (256, 96, 96, channels), dtype=np.uint8), np.ones(256, np.float32))
  pol = None
  if policy_batch:
    p = policy_batch
    pol = batches.PolicyObsBatch(obs[:p], rng.normal(size=(p, d)).astype(np.float32), rng.integers(0, 2, p).astype(np.int32),
                                np.full(p, -0.69, np.float32), rng.normal(size=p).astype(np.float32),
                                rng.normal(size=p).astype(np.float32))
  return rep, pol


def measure(channels, paths, policy_batch: int, repeats: int, rep_every: int) -> None:
  """Prints the path table, PPO and acting times and the compute-bound ceiling (module docstring)."""
  print("command: python " + " ".join(sys.argv))
  for line in hardware.header_lines():
    print(line)
  print(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}")
  rng = np.random.default_rng(0)
  rows = []
  act_ms = {}
  ppo_ms = None
  for c in channels:
    rep, pol = _batches(c, policy_batch, rng)
    for path in paths:
      cfg, learner, state = _setup(c, path, policy_batch)
      box = {"s": state}

      def rep_step():
        box["s"], m = learner.representation_update(box["s"], rep, pol)
        jax.block_until_ready(m)

      ms = _median_ms(rep_step, repeats)
      rows.append((c, path, ms))
      print(f"  C={c} {path:12s} representation_update {ms:9.1f} ms", flush=True)
      if c == 1 and path != "flax-f32" and (path, 1) not in act_ms:
        params = box["s"].params
        for b in (1, 8):
          obs = rng.integers(0, 256, (b, 96, 96, c), dtype=np.uint8)
          prev_mu, prev_a = np.zeros((b, 32), np.float32), np.zeros(b, np.int32)
          first = np.zeros(b, bool)
          key = jax.random.PRNGKey(0)
          act_ms[(path, b)] = _median_ms(
              lambda: jax.block_until_ready(learner.act(params, obs, prev_mu, prev_a, first, np.float32(0.1), key)),
              max(repeats, 20))
        if ppo_ms is None:
          T, N = 256, 8
          ro = rollout_lib.PPORollout(
              x=rng.normal(size=(T, N, 64)).astype(np.float32), actions=rng.integers(0, 2, (T, N)).astype(np.int32),
              logp=np.full((T, N), -0.69, np.float32), values=rng.normal(size=(T, N)).astype(np.float32),
              rewards=np.ones((T, N), np.float32), discounts=np.full((T, N), 0.99, np.float32),
              last_value=np.zeros(N, np.float32))

          def ppo_step():
            box["s"], m, _ = learner.policy_update(box["s"], ro)
            jax.block_until_ready(m)

          ppo_ms = _median_ms(ppo_step, repeats)
  print()
  print(f"representation_update, batch 256 + policy batch {policy_batch}, 96x96xC (median of {repeats}):")
  print(f"{'C':>2} {'path':12s} {'ms':>9} {'x faster than flax-f32':>24}")
  for c, path, ms in rows:
    base = next((m for cc, pp, m in rows if cc == c and pp == "flax-f32"), None)
    ratio = f"{base / ms:.1f}x" if base else "-"
    print(f"{c:>2} {path:12s} {ms:9.1f} {ratio:>24}")
  if ppo_ms is not None:
    print(f"\nppo_update, 2048-step rollout, 10 epochs x minibatch 64: {ppo_ms:.1f} ms")
  for (path, b), ms in sorted(act_ms.items()):
    print(f"act ({path}), batch {b}: {ms:.2f} ms")
  if ppo_ms is not None and act_ms:
    print(f"\ncompute-bound ceiling at one representation update every {rep_every} env steps:")
    for c, path, ms in rows:
      act8 = act_ms.get((path, 8), next(iter(act_ms.values())))
      per = ms + ppo_ms * rep_every / 2048 + act8 * rep_every / 8
      print(f"  C={c} {path:12s} {rep_every / per * 1000:8.1f} env steps/s")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _PLAN.value:
    bench.print_plan(agents, _CONFIG.value, cli.config_file(), _SET.value, _REPEATS.value, not _NO_ENVS.value,
                     _EVAL_LEN.value)
    return 0
  unknown = [p for p in _PATHS.value if p not in PATHS]
  if unknown:
    raise UsageError(f"unknown path(s) {unknown} in --paths; expected some of {', '.join(PATHS)}")
  measure(cli.int_list(_CHANNELS), _PATHS.value, _POLICY_BATCH.value, _REPEATS.value, _REP_EVERY.value)
  return 0


if __name__ == "__main__":
  cli.run(main)
