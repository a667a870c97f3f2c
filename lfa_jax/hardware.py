"""The machine a run is on: CPU model, its bf16-relevant flags, and the compute dtype 'auto' picks.

`net.compute_dtype = 'auto'` resolves to bfloat16 where it is fast: on a GPU/TPU
backend, and on a CPU that computes bf16 natively (AMX-BF16 or AVX512-BF16 in its
flags). Elsewhere XLA emulates bf16 and it is barely faster than float32, so 'auto'
picks float32. Where the flags cannot be read (no /proc/cpuinfo), a short measured
probe of a bf16 against a float32 matmul decides.

`resolve_config(config, workdir)` does this once per run, before the networks are
built and config.json is written: the run keeps the resolved dtype, and a resumed
run with 'auto' keeps the dtype in its workdir's config.json.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from pathlib import Path
from typing import Optional

from lfa_jax.config import COMPUTE_DTYPES

log = logging.getLogger(__name__)

AUTO = "auto"
# The dtypes 'auto' chooses between: every value of net.compute_dtype but 'auto' itself.
DTYPES = tuple(d for d in COMPUTE_DTYPES if d != AUTO)
# CPU flags that matter for the conv/matmul speed of the networks, as /proc/cpuinfo names them.
RELEVANT_FLAGS = ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "avx512_vnni")
# Either of these means the CPU computes bf16 dot products natively (XLA/oneDNN use them).
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
ACCELERATORS = ("gpu", "cuda", "rocm", "tpu")
CPUINFO = "/proc/cpuinfo"


def read_cpuinfo(path: str = CPUINFO) -> Optional[str]:
  """The text of /proc/cpuinfo, or None where there is none (not Linux)."""
  try:
    return Path(path).read_text()
  except OSError:
    return None


def _first_field(text: str, names) -> Optional[str]:
  for line in text.splitlines():
    key, sep, value = line.partition(":")
    if sep and key.strip().lower() in names:
      return value.strip()
  return None


def cpu_model(cpuinfo: Optional[str]) -> str:
  """The CPU's model name ('model name' on x86, 'Hardware'/'CPU part' elsewhere), or 'unknown CPU'."""
  if cpuinfo:
    name = _first_field(cpuinfo, ("model name", "hardware", "cpu model", "processor name"))
    if name:
      return " ".join(name.split())
  import platform
  return platform.processor() or platform.machine() or "unknown CPU"


def cpu_flags(cpuinfo: Optional[str]) -> Optional[frozenset]:
  """The first CPU's flags ('flags' on x86, 'Features' on ARM); None when unreadable."""
  if not cpuinfo:
    return None
  flags = _first_field(cpuinfo, ("flags", "features"))
  return frozenset(flags.split()) if flags is not None else None


def relevant_flags(flags: Optional[frozenset]) -> tuple:
  """Which of RELEVANT_FLAGS the CPU has, in RELEVANT_FLAGS order."""
  return tuple(f for f in RELEVANT_FLAGS if flags and f in flags)


def native_bf16(flags: Optional[frozenset]) -> Optional[bool]:
  """True / False from the flags; None when there are no x86 flags to read."""
  if not flags or not any(f.startswith(("sse", "avx")) for f in flags):
    return None
  return any(f in flags for f in NATIVE_BF16_FLAGS)


def default_backend() -> str:
  import jax
  return jax.default_backend()


@functools.lru_cache(maxsize=1)
def probe_bf16_speedup(size: int = 512, repeats: int = 5) -> float:
  """Measured time of a float32 matmul over a bf16 one on this CPU (> 1: bf16 is faster)."""
  import jax
  import jax.numpy as jnp

  def best(dtype):
    a = jnp.ones((size, size), dtype)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      f(a).block_until_ready()
      times.append(time.perf_counter() - t0)
    return min(times)

  return best(jnp.float32) / best(jnp.bfloat16)


def choose_dtype(backend: str, flags: Optional[frozenset], probe=None) -> tuple[str, str]:
  """(dtype, reason) that 'auto' resolves to for a backend and CPU flags; `probe()` -> bf16 speedup."""
  if backend.lower() in ACCELERATORS:
    return "bfloat16", f"{backend} backend"
  native = native_bf16(flags)
  if native is True:
    return "bfloat16", "native bf16 on this CPU (" + ", ".join(f for f in NATIVE_BF16_FLAGS if f in flags) + ")"
  if native is False:
    return "float32", "no native bf16 on this CPU (no amx_bf16 / avx512_bf16): bf16 would be emulated"
  speedup = (probe or probe_bf16_speedup)()
  dtype = "bfloat16" if speedup >= 1.3 else "float32"
  return dtype, f"CPU flags unreadable; measured bf16 matmul speedup {speedup:.2f}x"


@functools.lru_cache(maxsize=None)
def resolve_here(backend: str) -> tuple[str, str]:
  """(dtype, reason) that 'auto' resolves to on this machine's `backend`, read once per process (cached)."""
  return choose_dtype(backend, cpu_flags(read_cpuinfo()))


def resolve_compute_dtype(name: str, backend: Optional[str] = None) -> str:
  """'float32' / 'bfloat16' as given; 'auto' as this machine picks it (see `choose_dtype`)."""
  if name in DTYPES:
    return name
  if name != AUTO:
    raise ValueError(f"net.compute_dtype must be 'auto', 'float32' or 'bfloat16', got {name!r}")
  return resolve_here(backend or default_backend())[0]


def describe(cpuinfo: Optional[str] = None, backend: Optional[str] = None) -> str:
  """One line: CPU model, cores, relevant flags, whether bf16 is native, and the JAX backend."""
  cpuinfo = read_cpuinfo() if cpuinfo is None else cpuinfo
  flags = cpu_flags(cpuinfo)
  have = relevant_flags(flags)
  native = native_bf16(flags)
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  bf16 = {True: "native bf16", False: "NO native bf16 (bf16 is emulated)", None: "bf16 support unknown"}[native]
  return (f"{cpu_model(cpuinfo)}, {cores} cores; flags: {' '.join(have) if have else 'none of ' + ' '.join(RELEVANT_FLAGS)}; "
          f"{bf16}; jax backend {backend or default_backend()}")


def header_lines(cpuinfo: Optional[str] = None, backend: Optional[str] = None) -> list:
  """What a benchmark prints first: the machine, and a plain warning where bf16 is not native."""
  cpuinfo = read_cpuinfo() if cpuinfo is None else cpuinfo
  backend = backend or default_backend()
  lines = [f"machine: {describe(cpuinfo, backend)}"]
  if backend.lower() not in ACCELERATORS and native_bf16(cpu_flags(cpuinfo)) is False:
    lines.append("note: this CPU has no native bf16 (no amx_bf16 / avx512_bf16): bf16 is emulated here and its "
                 "timings are no guide to a bf16 CPU; compute_dtype 'auto' picks float32 on this machine")
  return lines


def _saved_dtype(workdir) -> Optional[str]:
  """The resolved dtype of a workdir that has checkpoints; None for a fresh one."""
  path, ckpts = Path(workdir) / "config.json", Path(workdir) / "checkpoints"
  if not path.exists() or not (ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir())):
    return None  # no checkpoint: a config.json left by a run that failed early binds nothing
  try:
    dtype = json.loads(path.read_text()).get("net", {}).get("compute_dtype")
  except (OSError, json.JSONDecodeError):
    return None  # write_config reports a corrupt file
  return dtype if dtype in DTYPES else None


def resolve_config(config, workdir=None):
  """A copy of `config` with net.compute_dtype resolved and log.machine set; logs both.

  'auto' becomes the dtype of the workdir's config.json when the workdir has checkpoints
  (a resumed run keeps the dtype it started with), else this machine's choice. An explicit float32 or
  bfloat16 is kept as given (on resume too: it overrides the saved one).
  """
  c = config.copy_and_resolve_references()
  requested = c.net.compute_dtype
  backend = default_backend()
  machine = describe(backend=backend)
  saved = _saved_dtype(workdir) if workdir is not None and requested == AUTO else None
  if saved is not None:
    dtype, reason = saved, f"kept from {Path(workdir) / 'config.json'} (resumed run)"
  elif requested == AUTO:
    dtype, reason = resolve_here(backend)
  else:
    dtype, reason = resolve_compute_dtype(requested), "set in the config"
  c.net.compute_dtype = dtype
  c.log.machine = machine
  log.info("machine: %s", machine)
  log.info("net.compute_dtype %s -> %s: %s", requested, dtype, reason)
  return c
