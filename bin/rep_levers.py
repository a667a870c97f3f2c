"""Stage 1 under several representation settings, side by side, on the same random frames.

Each setting is a list of config overrides applied to `--config`; every setting trains a
fresh VAE + predictor with `pretrain_step` for `--updates` batches of replay pairs drawn
from the same random-policy frames, and is measured on the same held-out frames
(`lfa_jax.health`) every `--every` updates. Prints one table and writes JSON.

  python bin/rep_levers.py --config configs/takecover_cpu.py --updates 300 --every 100 \
      --setting base: --setting gauss:loss.recon=gaussian \
      --setting gauss_frame:loss.recon=gaussian,net.input_norm=frame --out levers.json
"""

from __future__ import annotations

import json
import sys
import time

import jax
import numpy as np
from absl import app, flags

from lfa_jax import config as config_lib
from lfa_jax import health
from lfa_jax import plan
from lfa_jax import trainer

_CONFIG = flags.DEFINE_string("config", "configs/takecover_cpu.py", "Base config file.")
_SETTING = flags.DEFINE_multi_string("setting", ["base:"], "name:key=value,key=value overrides of one setting.")
_UPDATES = flags.DEFINE_integer("updates", 300, "Pre-training updates per setting.")
_EVERY = flags.DEFINE_integer("every", 100, "Measure health every this many updates.")
_TRAIN_FRAMES = flags.DEFINE_integer("train_frames", 10_000, "Random-policy frames to train on.")
_HELD_FRAMES = flags.DEFINE_integer("held_frames", 1024, "Held-out frames to measure on.")
_CACHE = flags.DEFINE_string("cache", None, "npz file caching the frames between invocations.")
_OUT = flags.DEFINE_string("out", None, "Write every measurement here as JSON.")


def _setting(base, spec: str):
  """(name, config) of one --setting 'name:key=value,key=value' over a copy of `base`."""
  name, _, overrides = spec.partition(":")
  return name, plan.apply_overrides(base.copy_and_resolve_references(), list(filter(None, overrides.split(","))))


def _frames(config):
  if _CACHE.value:
    try:
      z = np.load(_CACHE.value)
      return (health.HeldOut(z["tr_obs"], z["tr_actions"], z["tr_successor"]),
              health.HeldOut(z["ho_obs"], z["ho_actions"], z["ho_successor"]))
    except FileNotFoundError:
      pass
  env_fn = trainer.make_env_fn(config)
  n = int(config.train.num_envs)
  train = health.collect_frames(env_fn, [trainer.train_env_seed(config, i) for i in range(n)], _TRAIN_FRAMES.value)
  held = health.collect_frames(env_fn, health.health_seeds(config.seed, n), _HELD_FRAMES.value)
  if _CACHE.value:
    np.savez(_CACHE.value, tr_obs=train.obs, tr_actions=train.actions, tr_successor=train.successor,
             ho_obs=held.obs, ho_actions=held.actions, ho_successor=held.successor)
  return train, held


def main(argv):
  del argv
  base = config_lib.load_config_file(_CONFIG.value)
  train, held = _frames(base)
  print(f"{len(train)} training frames ({int(train.successor.sum())} pairs), {len(held)} held-out frames", flush=True)
  rows = []
  for spec in _SETTING.value:
    name, config = _setting(base, spec)
    t0 = time.perf_counter()
    for u, state, m, batch in health.pretrain_on_frames(config, train, _UPDATES.value):
      if u % _EVERY.value == 0 or u == _UPDATES.value:
        jax.block_until_ready(m)
        train_s = time.perf_counter() - t0
        fig = health.measure(state.params, held, config.loss.recon, float(config.loss.recon_sigma))
        norms = health.term_grad_norms(state.params, batch, None, jax.random.PRNGKey(1), config.loss)
        row = {"setting": name, "updates": u, "train_s": train_s, **{k: v for k, v in fig.items()
                                                                     if not isinstance(v, list)}, **norms}
        rows.append(row)
        pvc = row["pred_vs_copy"]
        print(f"{name:>14} u={u:5d} {train_s:7.1f}s  kl={row['kl_total']:7.2f} active={row['active_units']:2d} "
              f"gap_mu={row['gap_closed_mu']:.3f} gap_z={row['gap_closed_sample']:.3f} "
              f"r2_mu={row['pixel_r2_mu']:.3f} pred/copy={pvc if pvc is None else round(pvc, 3)} "
              f"nonfinite={int(m['nonfinite'])}", flush=True)
        t0 = time.perf_counter() - train_s  # the measuring is not training time
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump({"command": " ".join(sys.argv), "rows": rows}, f, indent=1)


if __name__ == "__main__":
  app.run(main)
