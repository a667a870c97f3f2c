#!/usr/bin/env python
"""The float32 'gemm' products through numpy (OpenBLAS) via jax.pure_callback, against XLA's dot, in one process.

  python bin/bench_blas_callback.py --repeats 3

On CPUs without native bf16 XLA's dot library reached 30 to 115 GFLOP/s on the update's shapes where
numpy's sgemm reached 105 to 155 (2-core AMD EPYC, AVX2). This times the representation update's work
(as `bin/bench_layers.py --what rep`, C = 1, batch 256) with every float32 product of lfa_jax.nets.layers
(`_mm`, `_rows_t_mm`) handed to numpy, alternating with the unchanged path, and prints both and their ratio.

Measured on that EPYC beside a training run (load average 2 to 4; ratios are the robust part):
xla 7.27 to 8.09 s, numpy callbacks 19.5 to 27.2 s: 3.1x and 3.2x slower in two runs (3 and 2 calls
each); alone on the machine (load 2.3, one call each) 3.68 against 10.72 s, 2.9x. The gradients agree
to a relative L2 difference of 3e-3. The path was not kept (where the time goes inside the callbacks
was not measured further).
"""

import os
import sys
import time

import numpy as np
import jax
import jax.numpy as jnp
from absl import flags

from lfa_jax import cli
from lfa_jax.nets import layers
from lfa_jax.nets import networks as nets
from lfa_jax.run import bench

_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed calls of each path, alternated.")
_BATCH = flags.DEFINE_integer("batch", 256, "Batch size.")
F32 = jnp.float32


def _callback_products():
  """Versions of layers._mm / layers._rows_t_mm that compute float32 products in numpy."""
  orig_mm, orig_rt = layers._mm, layers._rows_t_mm

  def mm(a, b):
    if a.dtype != F32 or b.dtype != F32:
      return orig_mm(a, b)
    a2 = a.reshape(-1, a.shape[-1])
    out = jax.pure_callback(np.matmul, jax.ShapeDtypeStruct((a2.shape[0], b.shape[1]), F32), a2, b)
    return out.reshape(*a.shape[:-1], b.shape[1])

  def rows_t_mm(a4, b):
    if a4.dtype != F32:
      return orig_rt(a4, b)
    a = a4.reshape(-1, a4.shape[-1])
    return jax.pure_callback(lambda x, y: np.matmul(x.T, y), jax.ShapeDtypeStruct((a.shape[1], b.shape[1]), F32),
                             a, b)
  return mm, rows_t_mm


def main(argv):
  del argv
  b, c = _BATCH.value, 1
  rng = np.random.default_rng(0)
  spec = nets.NetSpec(obs_shape=(96, 96, c), action=nets.ActionSpec("discrete", 3), conv_impl="gemm",
                      compute_dtype="float32")
  params = nets.init_from_spec(jax.random.PRNGKey(0), spec)
  obs = [jnp.asarray(rng.integers(0, 256, (b, 96, 96, c), dtype=np.uint8)) for _ in range(3)]
  act = jnp.asarray(rng.integers(0, 3, b).astype(np.int32))
  eps = jnp.asarray(rng.normal(size=(b, 32)).astype(np.float32))

  _, rep_loss = bench.representation_losses(eps)
  args = (params, obs[0], obs[1], obs[2], act)
  f_xla = jax.jit(jax.grad(rep_loss)).lower(*args).compile()
  orig = layers._mm, layers._rows_t_mm
  layers._mm, layers._rows_t_mm = _callback_products()
  try:
    f_np = jax.jit(jax.grad(rep_loss)).lower(*args).compile()
  finally:
    layers._mm, layers._rows_t_mm = orig
  g_xla, g_np = f_xla(*args), f_np(*args)
  rel = max(float(jnp.linalg.norm(x - y) / (jnp.linalg.norm(x) + 1e-30))
            for x, y in zip(jax.tree.leaves(g_xla), jax.tree.leaves(g_np)))
  times = {"xla": [], "numpy": []}
  for _ in range(_REPEATS.value):
    for name, f in (("xla", f_xla), ("numpy", f_np)):
      tick = time.perf_counter()
      jax.block_until_ready(f(*args))
      times[name].append(time.perf_counter() - tick)
  print(f"command: {' '.join(sys.argv)}")
  print(f"gradients agree: largest relative L2 difference over the param leaves {rel:.2e}")
  for name, t in times.items():
    print(f"{name:6s} " + " ".join(f"{x:.2f}" for x in t) + f" s (median {np.median(t):.2f})")
  print(f"numpy / xla: {np.median(times['numpy']) / np.median(times['xla']):.2f}x; "
        f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
  cli.run(main)
