"""Representation health: figures against independent numpy references, per-term gradients, errors."""

import json
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import small_config
from lfa_jax import envs
from lfa_jax.agents import lfa_health
from lfa_jax.analysis import diagnose
from lfa_jax.envs import toy
from lfa_jax.nets import networks as nets
from lfa_jax.run import evaluation
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.agents import lfa_losses

ROOT = Path(__file__).resolve().parents[2]


def _toy_env_fn(size=32):
  return lambda seed: envs.make_env("toy", seed=seed, image_size=size, frame_skip=0)


@pytest.fixture(scope="module")
def held():
  return lfa_health.collect_frames(_toy_env_fn(), [11, 12], 96)


def test_collect_frames_is_fixed_by_its_seeds_and_marks_episode_ends(held):
  again = lfa_health.collect_frames(_toy_env_fn(), [11, 12], 96)
  np.testing.assert_array_equal(held.obs, again.obs)
  np.testing.assert_array_equal(held.actions, again.actions)
  chex.assert_shape(held.obs, (96, 32, 32, 1))
  assert held.obs.dtype == np.uint8 and held.successor.dtype == bool
  # the last frame of each environment's block has no successor in the set
  assert not held.successor[47] and not held.successor[-1]
  assert held.successor.sum() >= 90
  other = lfa_health.collect_frames(_toy_env_fn(), [13, 14], 96)
  assert not np.array_equal(held.obs, other.obs)


def test_collect_frames_turns_a_missing_simulator_into_a_clear_error():
  def broken(seed):
    raise ImportError("vizdoom is not installed")
  with pytest.raises(lfa_health.HealthError, match="vizdoom is not installed"):
    lfa_health.collect_frames(broken, [1], 8)
  with pytest.raises(ValueError, match="frames >= 2"):
    lfa_health.collect_frames(_toy_env_fn(), [1], 1)


def test_health_seeds_are_apart_from_training_and_evaluation():
  c = small_config()
  seeds = set(lfa_health.health_seeds(c.seed, 8))
  assert not seeds & {seeds_lib.train_env_seed(c, i) for i in range(8)}
  assert not seeds & set(evaluation.env_seeds(c, "select"))


def _numpy_reference(params, held, recon, sigma):
  obs = jnp.asarray(held.obs)
  x = held.obs.astype(np.float64) / 255.0
  mu, logvar = map(np.asarray, nets.encode(params, obs))
  rec = np.asarray(nets.decode(params, jnp.asarray(mu)), np.float64)
  mean = x.mean(0, keepdims=True)
  if recon == "bce":
    def nll(p):
      p = np.clip(p, 1e-4, 1 - 1e-4)
      return -(x * np.log(p) + (1 - x) * np.log(1 - p)).reshape(len(x), -1).sum(-1)
  else:
    def nll(p):
      p = np.clip(p, 1e-4, 1 - 1e-4)
      return (0.5 * ((p - x) / sigma) ** 2 + np.log(sigma) + 0.5 * np.log(2 * np.pi)).reshape(len(x), -1).sum(-1)
  floor, at_mean, at_mu = nll(x), nll(np.broadcast_to(mean, x.shape)), nll(rec)
  kl = 0.5 * (np.exp(logvar) + mu ** 2 - 1 - logvar).sum(-1).mean()
  return {"kl_total": kl, "active_units": int((mu.var(0) > 0.01).sum()),
          "gap_closed_mu": (at_mean.mean() - at_mu.mean()) / (at_mean.mean() - floor.mean()),
          "pixel_r2_mu": 1 - ((rec - x) ** 2).sum() / ((mean - x) ** 2).sum(), "mu": mu}


@pytest.mark.parametrize("recon", ["bce", "gaussian"])
def test_measure_agrees_with_a_numpy_reference(held, recon):
  c = small_config()
  params = nets.init(jax.random.PRNGKey(3), held.obs.shape[1:], nets.ActionSpec("discrete", 3), c)
  fig = lfa_health.measure(params, held, recon, 0.1)
  ref = _numpy_reference(params, held, recon, 0.1)
  assert fig["frames"] == 96 and len(fig["kl_per_dim"]) == 8
  np.testing.assert_allclose(fig["kl_total"], ref["kl_total"], rtol=1e-4)
  assert fig["active_units"] == ref["active_units"]
  np.testing.assert_allclose(fig["gap_closed_mu"], ref["gap_closed_mu"], rtol=2e-3, atol=2e-3)
  np.testing.assert_allclose(fig["pixel_r2_mu"], ref["pixel_r2_mu"], rtol=1e-3, atol=1e-4)
  # predictor against copying, on consecutive frames of one episode only
  mu = ref["mu"]
  idx = np.nonzero(held.successor)[0]
  pred = np.asarray(nets.predict(params, jnp.asarray(mu[idx]), jnp.asarray(held.actions[idx], jnp.int32)))
  expected = np.sum((pred - mu[idx + 1]) ** 2, -1).mean() / np.sum((mu[idx] - mu[idx + 1]) ** 2, -1).mean()
  np.testing.assert_allclose(fig["pred_vs_copy"], expected, rtol=1e-4)


def _per_term_reference(params, batch, policy_batch, key, cfg):
  """Each term's encoder gradient by its own jax.grad, independent of the jacobian in `health`."""
  def term(i):
    return lambda enc: lfa_health.loss_terms(enc, params, batch, policy_batch, key, cfg)[0][i]
  names = lfa_health.loss_term_names(params.spec, policy_batch is not None)
  norm = lambda g: float(np.sqrt(sum(np.sum(np.square(x)) for x in jax.tree_util.tree_leaves(g))))
  out = {n: norm(jax.grad(term(i))(params.encoder)) for i, n in enumerate(names)}
  out["total"] = norm(jax.grad(lambda enc: jnp.sum(lfa_health.loss_terms(enc, params, batch, policy_batch, key,
                                                                         cfg)[0]))(params.encoder))
  return out


def test_term_grad_norms_match_separate_gradients(small_params, batches):
  params = small_params["discrete"]
  c = small_config()
  batch, pb = batches.rep(params.spec.action), batches.policy(params.spec.action)
  key = jax.random.PRNGKey(5)
  got = lfa_health.term_grad_norms(params, batch, pb, key, c.loss)
  ref = _per_term_reference(params, batch, pb, key, c.loss.to_dict())
  assert set(k.split("/")[-1] for k in got if "grad_norm" in k) == set(ref)
  for name, value in ref.items():
    np.testing.assert_allclose(got[f"rep/grad_norm/{name}"], value, rtol=1e-3, atol=1e-6)
  # the weighted terms add up to the representation loss the learner minimises
  terms, _ = lfa_health.loss_terms(params.encoder, params, batch, pb, key, c.loss.to_dict())
  _, m = lfa_losses.representation_loss(params, batch, pb, key, c.loss)
  terms = dict(zip(lfa_health.loss_term_names(params.spec, True), np.asarray(terms)))
  np.testing.assert_allclose(terms["recon"], float(m["vae/recon_nll"]), rtol=1e-4)
  np.testing.assert_allclose(terms["kl"], c.loss.beta * float(m["vae/kl"]), rtol=1e-4)
  np.testing.assert_allclose(terms["pred"], c.loss.pred_coef * float(m["pred/loss"]), rtol=1e-4)
  policy = terms["policy_surrogate"] + terms["policy_value"] + terms["policy_entropy"]
  np.testing.assert_allclose(policy, c.loss.policy_coef * float(m["rep/policy_term"]), rtol=1e-4)
  # without a policy batch (Stage 1) there are no policy terms
  stage1 = lfa_health.term_grad_norms(params, batch, None, key, c.loss)
  assert "rep/grad_norm/policy_surrogate" not in stage1 and "rep/grad_norm/recon" in stage1


def test_a_workdir_without_a_decoder_is_refused(tmp_path):
  c = small_config()
  c.algo = "ppo_stack"
  (tmp_path / "config.json").write_text(json.dumps(c.to_dict()))
  with pytest.raises(lfa_health.HealthError, match="no decoder"):
    diagnose.saved_health(tmp_path)
  out = subprocess.run([sys.executable, str(ROOT / "bin" / "health.py"), "--workdir", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT)
  assert out.returncode == 2
  assert "no decoder" in out.stderr and "Traceback" not in out.stderr
