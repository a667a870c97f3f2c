"""Stage 1 on real Take Cover frames must give a latent that sees: no collapsed VAE passes this.

A collapsed VAE (posterior = prior, decoder = the mean frame) trains without errors, so
only its health figures show it. This trains the VAE and predictor from scratch on
random-policy frames of the real simulator, at a reduced size (48x48 frames, three conv
layers), and measures them on held-out frames of other episodes (`lfa_jax.agents.lfa_health`).
The default representation settings pass; the paper's Bernoulli likelihood on raw
pixels (`OLD_SETTINGS`) collapses at this budget and fails the same bar:

  cd tests && python -c "import test_representation as t; \
      print(t.stage1_health(t.small_takecover_config(**t.OLD_SETTINGS)))"
"""

import jax
import numpy as np
import pytest

from lfa_jax import envs
from lfa_jax.agents import lfa_health
from lfa_jax.analysis import diagnose
from lfa_jax.config import default_config
from lfa_jax.run import seeds as seeds_lib

UPDATES = 150
# What the default settings must reach after UPDATES updates on these frames.
# Measured: the defaults reach 0.22 and 16 of 16 active units; OLD_SETTINGS -2.33 and 0 (KL 0.3 nats).
MIN_GAP_CLOSED = 0.15
MIN_ACTIVE_UNITS = 8
# The settings before the representation fixes: Bernoulli likelihood, pixels / 255.
OLD_SETTINGS = {"loss.recon": "bce", "net.input_norm": "none", "loss.free_bits": 0.0}


def small_takecover_config(**overrides):
  c = default_config()
  c.env_name = "takecover"
  c.env.image_size = 48
  c.net.channels = (16, 32, 64)
  c.net.latent_dim = 16
  c.net.hidden = 64
  c.net.compute_dtype = "float32"
  c.train.rep_batch = 64
  c.train.num_envs = 4
  c.optim.lr = 1e-3
  for key, value in overrides.items():
    group, field = key.split(".")
    c[group][field] = value
  return c


def stage1_health(config, updates: int = UPDATES, train_frames: int = 2048, held_frames: int = 512) -> dict:
  """Pre-trains a fresh VAE + predictor for `updates` batches of random-policy pairs; its health figures."""
  env_fn = envs.make_env_fn(config)
  seeds = [seeds_lib.train_env_seed(config, i) for i in range(int(config.train.num_envs))]
  train = lfa_health.collect_frames(env_fn, seeds, train_frames)
  held = lfa_health.collect_frames(env_fn, lfa_health.health_seeds(config.seed, config.train.num_envs), held_frames)
  for _, state, m, _ in diagnose.pretrain_on_frames(config, train, updates):
    pass
  jax.block_until_ready(m)
  return lfa_health.measure(state.params, held, config.loss.recon, float(config.loss.recon_sigma))


@pytest.mark.slow
def test_stage1_on_take_cover_frames_gives_a_latent_that_sees():
  pytest.importorskip("vizdoom")
  fig = stage1_health(small_takecover_config())
  print({k: v for k, v in fig.items() if not isinstance(v, list)})
  assert fig["gap_closed_mu"] >= MIN_GAP_CLOSED, fig
  assert fig["active_units"] >= MIN_ACTIVE_UNITS, fig
  assert fig["pred_vs_copy"] is not None and np.isfinite(fig["pred_vs_copy"])
