"""Tests for lfa_jax.agents.learner: which params each step touches, learning, recompiles, the non-finite guard, acting.

All steps run on the small config of conftest and share the session-scoped
`learners`, so each jitted step compiles once for the whole file.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax.agents import learner as learner_lib
from lfa_jax.nets import networks as nets
from lfa_jax.agents import lfa_losses
from lfa_jax.rl import losses
from lfa_jax.rl import schedules
from lfa_jax.rl import optim
from lfa_jax.rl import frozen
from lfa_jax.rl import guard

from conftest import small_config

REP = ("encoder", "decoder", "predictor")
POLICY = ("actor", "critic", "q")


def groups(params, names) -> dict:
  return {name: getattr(params, name) for name in names}


def assert_all_leaves_changed(before, after) -> None:
  flat_before, flat_after = jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after)
  assert len(flat_before) == len(flat_after) > 0
  unchanged = [i for i, (a, b) in enumerate(zip(flat_before, flat_after)) if np.array_equal(a, np.asarray(b))]
  assert not unchanged, f"{len(unchanged)} of {len(flat_before)} leaves did not change"


def assert_bitwise_equal(before, after) -> None:
  chex.assert_trees_all_equal(jax.tree_util.tree_map(np.asarray, after), before, strict=True)


def assert_finite_scalars(metrics) -> None:
  for name, value in metrics.items():
    chex.assert_shape(value, ())
    assert np.isfinite(value), name


def test_init_state(fresh_state):
  state = fresh_state("discrete")
  for counter in (state.rep_steps, state.ppo_steps, state.nonfinite_steps):
    chex.assert_shape(counter, ())
    chex.assert_type(counter, jnp.int32)
    assert int(counter) == 0
  # One optimiser state per group (clip, then AdamW); the policy group's covers the Q head too.
  assert set(state.rep_opt_state[1][0].mu) == set(REP)
  assert set(state.policy_opt_state[1][0].mu) == set(POLICY)


# ----------------------------------------------------------------------------- which params each step changes


def test_pretrain_step_changes_only_the_representation(learners, fresh_state, batches, host_copy):
  state = fresh_state("discrete")
  before, policy_opt = host_copy(state.params), host_copy(state.policy_opt_state)
  state, metrics = learners["discrete"].pretrain_step(state, batches.rep(nets.ActionSpec("discrete", 3)))
  assert_all_leaves_changed(groups(before, REP), groups(state.params, REP))
  assert_bitwise_equal(groups(before, POLICY), groups(state.params, POLICY))
  assert_bitwise_equal(policy_opt, state.policy_opt_state)
  assert (int(state.rep_steps), int(state.ppo_steps), int(state.nonfinite_steps)) == (1, 0, 0)
  assert set(metrics) == {"vae/loss", "vae/recon_nll", "vae/kl", "pred/loss", "rep/loss", "rep/grad_norm",
                          "nonfinite"}
  assert_finite_scalars(metrics)
  assert int(metrics["nonfinite"]) == 0


def test_representation_update_changes_only_the_representation(learners, fresh_state, batches, host_copy,
                                                                 action_specs):
  """The policy term trains the encoder; actor, critic and Q stay bitwise as they were."""
  spec = action_specs["discrete"]
  state = fresh_state("discrete")
  before, policy_opt = host_copy(state.params), host_copy(state.policy_opt_state)
  state, metrics = learners["discrete"].representation_update(state, batches.rep(spec), batches.policy(spec))
  assert_all_leaves_changed(groups(before, REP), groups(state.params, REP))
  assert_bitwise_equal(groups(before, POLICY), groups(state.params, POLICY))
  assert_bitwise_equal(policy_opt, state.policy_opt_state)
  assert (int(state.rep_steps), int(state.ppo_steps)) == (1, 0)
  assert "rep/policy_term" in metrics
  assert_finite_scalars(metrics)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_ppo_update_changes_only_the_policy(learners, fresh_state, batches, host_copy, action_specs, config, kind):
  state = fresh_state(kind)
  before, rep_opt = host_copy(state.params), host_copy(state.rep_opt_state)
  rollout = batches.rollout(action_specs[kind])
  state, metrics, (advantages, returns) = learners[kind].policy_update(state, rollout)
  assert_all_leaves_changed(groups(before, POLICY), groups(state.params, POLICY))
  assert_bitwise_equal(groups(before, REP), groups(state.params, REP))
  assert_bitwise_equal(rep_opt, state.rep_opt_state)
  assert (int(state.rep_steps), int(state.ppo_steps), int(state.nonfinite_steps)) == (0, 1, 0)
  assert_finite_scalars(metrics)
  assert {"ppo/loss", "ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl", "ppo/clip_frac",
          "ppo/q_loss", "nonfinite"} <= set(metrics)
  # GAE over the time-major rollout, bootstrapped from last_value; returns = advantages + values.
  values = np.concatenate([rollout.values, rollout.last_value[None]], axis=0)
  expected = losses.gae(rollout.rewards, rollout.discounts, values, config.loss.lam)
  chex.assert_shape([advantages, returns], rollout.rewards.shape)
  chex.assert_trees_all_close(advantages, expected, atol=1e-5, rtol=1e-5)
  chex.assert_trees_all_close(returns, expected + rollout.values, atol=1e-5, rtol=1e-5)


def test_ppo_update_rejects_a_ragged_rollout(learners, fresh_state, batches, action_specs):
  state = fresh_state("discrete")
  with pytest.raises(ValueError, match="divisible by train.minibatch"):
    learners["discrete"].policy_update(state, batches.rollout(action_specs["discrete"], t=5, n=3))


# ----------------------------------------------------------------------------- learning


def square_images(rng: np.random.Generator, size: int) -> np.ndarray:
  """Dark 16x16 frames with one bright 4x4 square each: structure a VAE can learn quickly."""
  obs = np.zeros((size, 16, 16, 1), np.uint8)
  for i, (y, x) in enumerate(rng.integers(0, 12, (size, 2))):
    obs[i, y:y + 4, x:x + 4] = 255
  return obs


def test_losses_decrease_on_a_fixed_batch(learners, fresh_state):
  rng = np.random.default_rng(0)
  obs = square_images(rng, 9)
  mask = np.ones(8, np.float32)
  batch = lfa_losses.RepBatch(obs[:-1], rng.integers(0, 3, 8).astype(np.int32), obs[1:], mask)
  state = fresh_state("discrete")
  history = []
  for _ in range(21):
    state, metrics = learners["discrete"].pretrain_step(state, batch)
    history.append({k: float(v) for k, v in metrics.items()})
  first, last = history[0], history[-1]
  assert last["vae/loss"] < 0.9 * first["vae/loss"], (first, last)
  assert last["vae/recon_nll"] < 0.9 * first["vae/recon_nll"], (first, last)
  assert int(state.rep_steps) == 21 and int(state.nonfinite_steps) == 0


def test_ppo_value_loss_decreases_on_a_fixed_rollout(learners, fresh_state, batches, action_specs):
  spec = action_specs["discrete"]
  rollout = batches.rollout(spec)
  state = fresh_state("discrete")
  value_losses = []
  for _ in range(8):
    state, metrics, _ = learners["discrete"].policy_update(state, rollout)
    value_losses.append(float(metrics["ppo/value_loss"]))
  assert value_losses[-1] < 0.9 * value_losses[0], value_losses


def test_ppo_update_stops_early_at_its_target_kl(fresh_state, batches, host_copy, action_specs):
  """train.target_kl reaches LFA's PPO step: the fixture rollout's logp is not the policy's, so it stops at once."""
  config = small_config(q_head=True)
  config.train.target_kl = 1e-6
  learner = learner_lib.Learner(config)
  state = fresh_state("discrete")
  before = host_copy(groups(state.params, POLICY))
  state, metrics, _ = learner.policy_update(state, batches.rollout(action_specs["discrete"]))
  assert float(metrics["ppo/kl_stop_frac"]) == 1.0
  assert_bitwise_equal(before, groups(state.params, POLICY))
  assert int(state.ppo_steps) == 1 and int(state.nonfinite_steps) == 0  # held back, not skipped as non-finite


# ----------------------------------------------------------------------------- recompiles


def act_inputs(batches, spec, step: int):
  n = 4
  return dict(obs=batches.obs(n), prev_mu=batches.normal(n, 8), prev_action=batches.actions(spec, (n,)),
              is_first=np.array([True, False, step % 2 == 0, False]),
              noise_scale=schedules.noise_scale(step * 1000, 10_000, 0.1, 0.01),
              key=jax.random.PRNGKey(step))


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_no_recompiles(learners, fresh_state, batches, action_specs, count_compiles, small_params, kind):
  """After the first call, new data of the same shapes (and new noise scales) reuses the compiled steps."""
  spec = action_specs[kind]
  learner = learners[kind]
  params = small_params[kind]
  state = fresh_state(kind)
  data = [dict(rep=batches.rep(spec), policy=batches.policy(spec), rollout=batches.rollout(spec),
               act=act_inputs(batches, spec, i)) for i in range(3)]
  # The representation steps compile once per action kind; the discrete kind checks them.
  names = ["policy_update", "act"] + (["pretrain_step", "representation_update"] if kind == "discrete" else [])
  steps = {name: getattr(learner, name) for name in names}

  def run_all(state, d):
    if "pretrain_step" in steps:
      state, _ = learner.pretrain_step(state, d["rep"])
      state, _ = learner.representation_update(state, d["rep"], d["policy"])
    state, _, _ = learner.policy_update(state, d["rollout"])
    return state, learner.act(params, **d["act"])

  state, _ = run_all(state, data[0])
  jax.block_until_ready(state)
  sizes = {name: fn._cache_size() for name, fn in steps.items()}
  with count_compiles() as compiles:
    for d in data[1:]:
      state, out = run_all(state, d)
    jax.block_until_ready((state, out))
  assert compiles.count == 0, compiles.names
  assert not compiles.traced, compiles.traced
  assert {name: fn._cache_size() for name, fn in steps.items()} == sizes
  # The host actor hands the noise over as a 0-d numpy float32: one more dispatch-cache
  # entry (numpy, not a jax.Array) but the same trace and executable.
  with count_compiles() as compiles:
    jax.block_until_ready(learner.act(params, **dict(data[2]["act"], noise_scale=np.asarray(0.0375, np.float32))))
  assert compiles.count == 0 and not compiles.traced, (compiles.names, compiles.traced)


def test_compile_counter_sees_compiles(count_compiles):
  """The counter used above does see a compilation (so a zero count means something)."""
  fn = jax.jit(lambda x: 2 * x + 1)
  with count_compiles() as compiles:
    fn(np.zeros(7, np.float32))
  assert compiles.count == 1 and fn._cache_size() == 1
  with count_compiles() as compiles:
    fn(np.ones(7, np.float32))
    fn(np.ones(8, np.float32))  # a new shape compiles again
  assert compiles.count == 1 and fn._cache_size() == 2


# ----------------------------------------------------------------------------- the non-finite guard


def test_nonfinite_representation_update_is_skipped(learners, fresh_state, batches, host_copy, action_specs):
  spec = action_specs["discrete"]
  learner = learners["discrete"]
  state = fresh_state("discrete")
  state, _ = learner.representation_update(state, batches.rep(spec), batches.policy(spec))
  before = host_copy((state.params, state.rep_opt_state, state.policy_opt_state))
  steps = int(state.rep_steps)
  bad = batches.policy(spec)
  bad.advantages[0] = np.nan  # normalised advantages: the whole policy term becomes NaN
  state, metrics = learner.representation_update(state, batches.rep(spec), bad)
  assert int(metrics["nonfinite"]) == 1
  assert not np.isfinite(float(metrics["rep/loss"]))
  assert_bitwise_equal(before, (state.params, state.rep_opt_state, state.policy_opt_state))
  assert int(state.nonfinite_steps) == 1 and int(state.rep_steps) == steps + 1  # attempted, so counted
  # The next finite batch trains again.
  state, metrics = learner.representation_update(state, batches.rep(spec), batches.policy(spec))
  assert int(metrics["nonfinite"]) == 0 and int(state.nonfinite_steps) == 1 and int(state.rep_steps) == steps + 2


def test_nonfinite_ppo_update_is_skipped(learners, fresh_state, batches, host_copy, action_specs):
  spec = action_specs["continuous"]
  learner = learners["continuous"]
  state = fresh_state("continuous")
  before = host_copy((state.params, state.rep_opt_state, state.policy_opt_state))
  rollout = batches.rollout(spec)
  rollout.rewards[:, :] = np.nan
  state, metrics, _ = learner.policy_update(state, rollout)
  assert int(metrics["nonfinite"]) == 1
  assert_bitwise_equal(before, (state.params, state.rep_opt_state, state.policy_opt_state))
  assert int(state.nonfinite_steps) == 1


def test_a_skipped_update_keeps_the_annealing_schedule(small_params, batches, host_copy):
  """A skipped (non-finite) update still takes its place in the step-size schedule: with optim.anneal_lr
  and optim.pretrain_anneal_lr on, the update after a skipped first one runs at the fraction of update 1
  (1 - 1/N), not again at update 0's, for PPO and for Stage 1 alike."""
  spec = nets.ActionSpec("discrete", 3)
  cfg = small_config(q_head=True)
  cfg.optim.anneal_lr = cfg.optim.pretrain_anneal_lr = True
  n_rl, n_pre = schedules.rl_updates(cfg), learner_lib.pretrain_updates(cfg)
  assert n_rl > 1 and n_pre > 1
  learner = learner_lib.Learner(cfg)

  def fresh(**counters):
    params = jax.tree_util.tree_map(jnp.asarray, host_copy(small_params["discrete"]))
    state = learner_lib.init_state(jax.random.PRNGKey(1), params, cfg)
    return state.replace(**{k: jnp.asarray(v, jnp.int32) for k, v in counters.items()})

  # PPO: every minibatch of the first rollout is non-finite, so that update is skipped whole.
  bad = batches.rollout(spec)
  bad.rewards[:, :] = np.nan
  state, metrics, _ = learner.policy_update(fresh(), bad)
  assert int(metrics["nonfinite"]) == 1 and int(state.ppo_steps) == 1
  state, metrics, _ = learner.policy_update(state, batches.rollout(spec))
  assert int(metrics["nonfinite"]) == 0 and int(state.ppo_steps) == 2
  np.testing.assert_allclose(float(metrics["ppo/lr"]), cfg.optim.lr * (1.0 - 1.0 / n_rl), rtol=1e-6)

  # Stage 1: the update after a skipped one equals update 1 of an untouched state with the same key.
  rep = batches.rep(spec)
  skipped, metrics = learner.pretrain_step(fresh(), rep._replace(mask=np.full_like(rep.mask, np.nan)))
  assert int(metrics["nonfinite"]) == 1
  key = host_copy(skipped.key)
  at_one = fresh(rep_steps=1).replace(key=jnp.asarray(key))
  at_zero = fresh(rep_steps=0).replace(key=jnp.asarray(key))
  got, metrics = learner.pretrain_step(skipped, rep)
  assert int(metrics["nonfinite"]) == 0 and int(got.rep_steps) == 2
  got = host_copy(got.params)
  want = host_copy(learner.pretrain_step(at_one, rep)[0].params)
  unannealed = host_copy(learner.pretrain_step(at_zero, rep)[0].params)
  assert_bitwise_equal(want, got)
  assert not all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(unannealed),
                                                      jax.tree_util.tree_leaves(got)))  # the fraction shows


def test_guarded_apply_keeps_params_and_optimizer_state_on_a_nonfinite_loss_or_gradient():
  """rl.guarded_apply, the guard every update step uses, on a two-leaf pytree (eager, no learner)."""
  opt = optim.make_optimizer({"max_grad_norm": 1.0, "lr": 0.1, "b1": 0.9, "b2": 0.999, "weight_decay": 0.0})
  params = {"a": jnp.ones(3), "b": jnp.zeros(())}
  state = opt.init(params)
  grads = {"a": jnp.full(3, 0.5), "b": jnp.asarray(1.0)}
  new, new_state, ok = guard.guarded_apply(opt, params, state, grads, jnp.asarray(2.0))
  assert bool(ok) and not np.array_equal(np.asarray(new["a"]), np.ones(3))
  for bad_grads, bad_loss in ((grads, jnp.asarray(np.nan)), (dict(grads, b=jnp.asarray(np.inf)), jnp.asarray(2.0))):
    kept, kept_state, ok = guard.guarded_apply(opt, new, new_state, bad_grads, bad_loss)
    assert not bool(ok)
    assert_bitwise_equal(jax.tree_util.tree_map(np.asarray, (new, new_state)), (kept, kept_state))
  assert bool(guard.all_finite()) and not bool(guard.all_finite(jnp.ones(2), {"x": jnp.asarray([0.0, np.nan])}))


# ----------------------------------------------------------------------------- acting


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_act_outputs(learners, small_params, batches, action_specs, kind):
  spec = action_specs[kind]
  params = small_params[kind]
  inputs = act_inputs(batches, spec, 0)
  n = inputs["obs"].shape[0]
  out = learners[kind].act(params, **inputs)
  chex.assert_shape([out.mu, out.zhat], (n, 8))
  chex.assert_shape([out.logp, out.value], (n,))
  chex.assert_shape(out.action, (n,) if spec.discrete else (n, spec.size))
  chex.assert_type(out.action, jnp.int32 if spec.discrete else jnp.float32)
  chex.assert_type([out.mu, out.zhat, out.logp, out.value], jnp.float32)
  mu, _ = nets.encode(params, inputs["obs"])
  zhat = nets.predict(params, inputs["prev_mu"], inputs["prev_action"])
  first = inputs["is_first"]
  chex.assert_trees_all_close(out.mu, mu, atol=1e-5, rtol=1e-5)
  np.testing.assert_array_equal(out.zhat[first], out.mu[first])  # zhat_0 = mu_0 at an episode start
  chex.assert_trees_all_close(out.zhat[~first], zhat[~first], atol=1e-5, rtol=1e-5)
  x = nets.policy_input(params.spec, out.mu, out.zhat)
  dist = nets.policy(params, x)
  # logp is the behaviour distribution's log-density of the action returned: policy + noise.
  noise = None if spec.discrete else inputs["noise_scale"]
  chex.assert_trees_all_close(out.logp, nets.log_prob(dist, out.action, noise), atol=1e-4, rtol=1e-4)
  chex.assert_trees_all_close(out.value, nets.value(params, x), atol=1e-5, rtol=1e-5)
  greedy = learners[kind].act_deterministic(params, **inputs)
  if spec.discrete:
    np.testing.assert_array_equal(greedy.action, nets.mode(dist))
  else:
    chex.assert_trees_all_close(greedy.action, nets.mode(dist), atol=1e-5, rtol=1e-5)


def test_act_noise_is_additive(learners, small_params, batches, action_specs):
  """Continuous exploration noise: executed = policy sample + noise_scale * N(0, 1), same key."""
  spec = action_specs["continuous"]
  params = small_params["continuous"]
  inputs = act_inputs(batches, spec, 0)
  actions = {s: learners["continuous"].act(params, **dict(inputs, noise_scale=jnp.float32(s))).action
             for s in (0.0, 0.25, 0.5)}
  step = actions[0.25] - actions[0.0]
  assert float(jnp.max(jnp.abs(step))) > 1e-3
  chex.assert_trees_all_close(actions[0.5] - actions[0.0], 2.0 * step, atol=1e-5, rtol=1e-4)


def _same_state_inputs(batches, spec, m: int, noise: float):
  """act inputs of m copies of one (obs, prev_mu, prev_action), so every row has the same loc and std."""
  one = act_inputs(batches, spec, 0)
  rep = lambda a: np.repeat(np.asarray(a)[1:2], m, axis=0)
  return dict(obs=rep(one["obs"]), prev_mu=rep(one["prev_mu"]), prev_action=rep(one["prev_action"]),
              is_first=np.zeros(m, bool), noise_scale=jnp.float32(noise), key=jax.random.PRNGKey(7))


def test_act_logp_is_the_density_of_the_executed_actions(learners, small_params, batches, action_specs):
  """Monte Carlo: the stored logp matches the density of many executed actions drawn from one state.

  The executed actions of one state are N(loc, std^2 + noise^2); a Gaussian fit to 100k of them and
  a histogram of them both agree with exp(logp), and the policy-only density (noise left out) does not.
  """
  spec, params = action_specs["continuous"], small_params["continuous"]
  m, noise = 100_000, 0.5
  out = learners["continuous"].act(params, **_same_state_inputs(batches, spec, m, noise))
  a, logp = np.asarray(out.action, np.float64), np.asarray(out.logp, np.float64)
  std = float(np.exp(params.actor["log_std"][0]))  # init_log_std, the same for both dimensions
  np.testing.assert_allclose(a.std(0), np.sqrt(std ** 2 + noise ** 2), rtol=0.02)
  # Gaussian fit of the executed actions (independent dimensions).
  mean, var = a.mean(0), a.var(0)
  fit = np.sum(-0.5 * (a - mean) ** 2 / var - 0.5 * np.log(2 * np.pi * var), axis=-1)
  assert np.mean(np.abs(fit - logp)) < 0.01 and np.quantile(np.abs(fit - logp), 0.99) < 0.03
  # Histogram: a bin's mass over its area is 1 / E[1 / density] over the samples in it.
  edges = [np.linspace(mean[d] - 1.5 * np.sqrt(var[d]), mean[d] + 1.5 * np.sqrt(var[d]), 7) for d in range(2)]
  counts, _, _ = np.histogram2d(a[:, 0], a[:, 1], bins=edges)
  area = np.diff(edges[0])[0] * np.diff(edges[1])[0]
  ix, iy = np.digitize(a[:, 0], edges[0]) - 1, np.digitize(a[:, 1], edges[1]) - 1
  inside = (ix >= 0) & (ix < 6) & (iy >= 0) & (iy < 6)
  inv_density = np.zeros((6, 6))
  np.add.at(inv_density, (ix[inside], iy[inside]), np.exp(-logp[inside]))
  populated = counts >= 2000
  ratio = (counts / (m * area))[populated] * (inv_density[populated] / counts[populated])
  assert populated.sum() >= 12
  np.testing.assert_allclose(ratio, 1.0, atol=0.06)
  # The policy-only density, which ignores the noise, is off by far more.
  dist = nets.policy(params, nets.policy_input(params.spec, out.mu, out.zhat))
  policy_only = np.asarray(nets.log_prob(dist, out.action))
  assert np.mean(np.abs(policy_only - fit)) > 0.3


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_ppo_ratio_is_one_on_the_acting_params(learners, small_params, batches, action_specs, kind):
  """The PPO loss, given each sample's noise, scores the stored actions as the acting policy did: ratio 1."""
  spec, params = action_specs[kind], small_params[kind]
  inputs = act_inputs(batches, spec, 0)
  out = learners[kind].act(params, **dict(inputs, noise_scale=jnp.float32(0.4)))
  n = out.logp.shape[0]
  x = nets.policy_input(params.spec, out.mu, out.zhat)
  noise_std = np.full(n, 0.0 if spec.discrete else 0.4, np.float32)
  batch = losses.PPOBatch(x, out.action, out.logp, batches.normal(n), batches.normal(n), noise_std)
  _, metrics = losses.ppo_loss(params, batch, clip=0.2, value_coef=0.5, entropy_coef=0.0)
  assert abs(float(metrics["ppo/approx_kl"])) < 1e-6 and float(metrics["ppo/clip_frac"]) == 0.0
  if not spec.discrete:  # without the noise the ratio refers to another distribution
    _, wrong = losses.ppo_loss(params, batch._replace(noise_std=None), clip=0.2, value_coef=0.5, entropy_coef=0.0)
    assert float(wrong["ppo/approx_kl"]) > 0.01


def test_noise_scale_schedule():
  values = [schedules.noise_scale(s, 1000, 0.1, 0.01) for s in (0, 500, 1000, 5000)]
  for v in values:
    chex.assert_shape(v, ())
    chex.assert_type(v, jnp.float32)
  np.testing.assert_allclose(values, [0.1, 0.055, 0.01, 0.01], rtol=1e-6)


def test_pred_lr_scale_multiplies_only_the_predictors_step(small_params, batches, host_copy):
  """One Stage 1 step from the same state: the predictor moves `scale` times as far; encoder and decoder
  move exactly as with scale 1 (Adam's step does not depend on the scale of other components)."""
  spec = nets.ActionSpec("discrete", 3)
  batch = batches.rep(spec)
  before = host_copy(small_params["discrete"])
  moved = {}
  for scale in (1.0, 3.0):
    cfg = small_config(q_head=True)
    cfg.optim.pred_lr_scale = scale
    params = jax.tree_util.tree_map(jnp.asarray, host_copy(before))
    state = learner_lib.init_state(jax.random.PRNGKey(1), params, cfg)
    state, metrics = learner_lib.Learner(cfg).pretrain_step(state, batch)
    assert int(metrics["nonfinite"]) == 0
    moved[scale] = {name: jax.tree_util.tree_map(lambda a, b: np.asarray(a) - b, getattr(state.params, name),
                                                 getattr(before, name)) for name in REP}
  for name in ("encoder", "decoder"):
    chex.assert_trees_all_close(moved[3.0][name], moved[1.0][name], atol=1e-7, rtol=1e-5)
  chex.assert_trees_all_close(moved[3.0]["predictor"],
                              jax.tree_util.tree_map(lambda d: 3.0 * d, moved[1.0]["predictor"]), atol=1e-7, rtol=1e-5)
  assert max(float(np.max(np.abs(d))) for d in jax.tree_util.tree_leaves(moved[1.0]["predictor"])) > 1e-6


def test_pretrain_lr_scale_multiplies_stage1s_step_and_leaves_stage2s(small_params, batches, host_copy):
  """From the same state, Stage 1's step moves every representation parameter `scale` times as far as
  with scale 1; Stage 2's joint update moves them exactly as with scale 1; the optimizer state has one
  structure for both stages."""
  spec = nets.ActionSpec("discrete", 3)
  batch, policy = batches.rep(spec), batches.policy(spec)
  before = host_copy(small_params["discrete"])
  moved = {}
  for scale in (1.0, 2.0):
    cfg = small_config(q_head=True)
    cfg.optim.pretrain_lr_scale = scale
    learner = learner_lib.Learner(cfg)
    for stage in ("pretrain", "joint"):
      params = jax.tree_util.tree_map(jnp.asarray, host_copy(before))
      state = learner_lib.init_state(jax.random.PRNGKey(1), params, cfg)
      treedef = jax.tree_util.tree_structure(state.rep_opt_state)
      if stage == "pretrain":
        state, metrics = learner.pretrain_step(state, batch)
      else:
        state, metrics = learner.representation_update(state, batch, policy)
      assert int(metrics["nonfinite"]) == 0
      assert jax.tree_util.tree_structure(state.rep_opt_state) == treedef
      moved[scale, stage] = {name: jax.tree_util.tree_map(lambda a, b: np.asarray(a) - b, getattr(state.params, name),
                                                          getattr(before, name)) for name in REP}
  chex.assert_trees_all_close(moved[2.0, "pretrain"], jax.tree_util.tree_map(lambda d: 2.0 * d, moved[1.0, "pretrain"]),
                              atol=1e-7, rtol=1e-5)
  chex.assert_trees_all_close(moved[2.0, "joint"], moved[1.0, "joint"], atol=1e-7, rtol=1e-5)
  for stage in ("pretrain", "joint"):
    assert max(float(np.max(np.abs(d))) for d in jax.tree_util.tree_leaves(moved[1.0, stage])) > 1e-6


def test_pretrain_lr_scale_equals_a_larger_lr_in_stage1(small_params, batches, host_copy):
  """Two Stage 1 steps at lr with pretrain_lr_scale 2 land where two steps at lr 2 * lr do (AdamW with
  weight decay included): the option is exactly a Stage-1-only step size."""
  spec = nets.ActionSpec("discrete", 3)
  batch = batches.rep(spec)
  before = host_copy(small_params["discrete"])
  got = {}
  for name, lr, scale in (("scaled", 3e-4, 2.0), ("lr", 6e-4, 1.0)):
    cfg = small_config(q_head=True)
    cfg.optim.lr, cfg.optim.pretrain_lr_scale, cfg.optim.weight_decay = lr, scale, 0.1
    learner = learner_lib.Learner(cfg)
    state = learner_lib.init_state(jax.random.PRNGKey(1), jax.tree_util.tree_map(jnp.asarray, host_copy(before)), cfg)
    for _ in range(2):
      state, _ = learner.pretrain_step(state, batch)
    got[name] = host_copy({n: getattr(state.params, n) for n in REP})
  chex.assert_trees_all_close(got["scaled"], got["lr"], atol=1e-6, rtol=1e-5)


def test_anneal_lr_runs_update_k_at_its_fraction_of_lr(small_params, batches, host_copy):
  """With optim.anneal_lr, the PPO update after k updates lands exactly where a constant-lr update at
  lr * (1 - k / N) does (every minibatch of both epochs, weight decay included), and so does the
  representation update that follows it; Stage 1 is not annealed; the optimiser states keep one
  structure, so checkpoints with and without annealing restore into each other."""
  spec = nets.ActionSpec("discrete", 3)
  batch, policy, rollout = batches.rep(spec), batches.policy(spec), batches.rollout(spec)
  before = host_copy(small_params["discrete"])
  base = small_config(q_head=True)
  base.optim.weight_decay = 0.1
  n = schedules.rl_updates(base)
  assert n == -(-(base.train.total_steps - base.train.pretrain_steps) // (base.train.num_envs * base.train.rollout_len))
  k = n // 2
  assert 0 < k < n
  frac = 1.0 - k / n

  def run(anneal: bool, lr: float):
    cfg = small_config(q_head=True)
    cfg.optim.weight_decay, cfg.optim.anneal_lr, cfg.optim.lr = 0.1, anneal, lr
    learner = learner_lib.Learner(cfg)
    state = learner_lib.init_state(jax.random.PRNGKey(1), jax.tree_util.tree_map(jnp.asarray, host_copy(before)), cfg)
    state = state.replace(ppo_steps=jnp.asarray(k, jnp.int32))
    trees = (jax.tree_util.tree_structure(state.rep_opt_state), jax.tree_util.tree_structure(state.policy_opt_state))
    stage1, _ = learner.pretrain_step(jax.tree_util.tree_map(jnp.copy, state), batch)
    state, ppo_metrics, _ = learner.policy_update(state, rollout)
    state, rep_metrics = learner.representation_update(state, batch, policy)
    assert int(ppo_metrics["nonfinite"]) == 0 and int(rep_metrics["nonfinite"]) == 0
    assert (jax.tree_util.tree_structure(state.rep_opt_state), jax.tree_util.tree_structure(state.policy_opt_state)) == trees
    return host_copy(stage1.params), host_copy(state.params), float(ppo_metrics["ppo/lr"])

  lr = base.optim.lr
  s1_annealed, annealed, annealed_lr = run(True, lr)
  s1_const, at_fraction, fraction_lr = run(False, lr * frac)
  s1_full, full, _ = run(False, lr)
  chex.assert_trees_all_close(annealed, at_fraction, atol=1e-7, rtol=1e-5)
  np.testing.assert_allclose([annealed_lr, fraction_lr], [lr * frac] * 2, rtol=1e-6)
  chex.assert_trees_all_close(s1_annealed, s1_full, atol=1e-7, rtol=1e-5)  # Stage 1 keeps lr
  # ... and the annealed steps are really shorter than the full-lr ones.
  for name in POLICY[:2] + REP:
    step = lambda p: np.sqrt(sum(float(np.sum((np.asarray(a) - b) ** 2)) for a, b in
                                 zip(jax.tree_util.tree_leaves(getattr(p, name)),
                                     jax.tree_util.tree_leaves(getattr(before, name)))))
    assert step(annealed) < 0.8 * step(full), name


def test_lr_fraction_goes_linearly_from_one_to_one_over_n():
  cfg = frozen.freeze_config(small_config())
  assert float(schedules.lr_fraction(5, cfg)) == 1.0  # off by default
  cfg["optim"]["anneal_lr"] = True
  t = cfg["train"]
  t["total_steps"] = t["pretrain_steps"] + 10 * t["num_envs"] * t["rollout_len"] - 1  # a last, partial rollout
  n = schedules.rl_updates(cfg)
  assert n == 10
  got = np.array([float(schedules.lr_fraction(k, cfg)) for k in range(n + 3)])
  np.testing.assert_allclose(got[:n], 1.0 - np.arange(n) / n, rtol=1e-6)
  np.testing.assert_allclose(got[n:], 1.0 / n, rtol=1e-6)  # clipped past the schedule, never 0 or negative


def test_pretrain_lr_fraction_goes_linearly_over_stage_1s_planned_updates():
  cfg = frozen.freeze_config(small_config())
  assert float(learner_lib.pretrain_lr_fraction(7, cfg)) == 1.0  # off by default
  cfg["optim"]["pretrain_anneal_lr"] = True
  t = cfg["train"]
  t.update(pretrain_steps=1000, replay_capacity=10_000, pretrain_batch=64, pretrain_epochs=3)
  n = learner_lib.pretrain_updates(cfg)
  assert n == 3 * ((1000 - t["num_envs"]) // 64)  # every stream loses its last pair
  got = np.array([float(learner_lib.pretrain_lr_fraction(k, cfg)) for k in range(n + 3)])
  np.testing.assert_allclose(got[:n], 1.0 - np.arange(n) / n, rtol=1e-6)
  np.testing.assert_allclose(got[n:], 1.0 / n, rtol=1e-6)  # clipped, never 0 or negative
  t["pretrain_epochs"] = 0
  assert learner_lib.pretrain_updates(cfg) == 0 and float(learner_lib.pretrain_lr_fraction(0, cfg)) == 1.0


def test_pretrain_anneal_lr_runs_stage_1_update_k_at_its_fraction(small_params, batches, host_copy):
  """With optim.pretrain_anneal_lr, the Stage 1 update after k of them lands where a constant update at
  pretrain_lr_scale * lr * (1 - k / N) does; Stage 2's representation update keeps lr; the optimiser
  state keeps one structure."""
  spec = nets.ActionSpec("discrete", 3)
  batch, policy = batches.rep(spec), batches.policy(spec)
  before = host_copy(small_params["discrete"])
  base = small_config()
  n = learner_lib.pretrain_updates(base)
  assert n > 2
  k = n // 2
  frac = 1.0 - k / n

  def run(anneal: bool, lr: float):
    cfg = small_config()
    cfg.optim.weight_decay, cfg.optim.pretrain_lr_scale = 0.1, 2.0
    cfg.optim.pretrain_anneal_lr, cfg.optim.lr = anneal, lr
    learner = learner_lib.Learner(cfg)
    state = learner_lib.init_state(jax.random.PRNGKey(1), jax.tree_util.tree_map(jnp.asarray, host_copy(before)), cfg)
    state = state.replace(rep_steps=jnp.asarray(k, jnp.int32))
    tree = jax.tree_util.tree_structure(state.rep_opt_state)
    stage2, m2 = learner.representation_update(jax.tree_util.tree_map(jnp.copy, state), batch, policy)
    state, m1 = learner.pretrain_step(state, batch)
    assert int(m1["nonfinite"]) == 0 and int(m2["nonfinite"]) == 0 and int(state.rep_steps) == k + 1
    assert jax.tree_util.tree_structure(state.rep_opt_state) == tree
    return host_copy(state.params), host_copy(stage2.params)

  lr = base.optim.lr
  annealed, s2_annealed = run(True, lr)
  at_fraction, _ = run(False, lr * frac)
  full, s2_full = run(False, lr)
  chex.assert_trees_all_close(annealed, at_fraction, atol=1e-7, rtol=1e-5)
  chex.assert_trees_all_close(s2_annealed, s2_full, atol=1e-7, rtol=1e-5)  # Stage 2 keeps lr
  for name in REP:
    step = lambda p: np.sqrt(sum(float(np.sum((np.asarray(a) - b) ** 2)) for a, b in
                                 zip(jax.tree_util.tree_leaves(getattr(p, name)),
                                     jax.tree_util.tree_leaves(getattr(before, name)))))
    assert step(annealed) < 0.8 * step(full), name
