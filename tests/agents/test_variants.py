"""The ablation variants: which params each training stage changes, and rnn_pred's truncated BPTT.

The per-variant tests run the real training loop (`lfa_jax.run.loop`, toy env in-process,
24x24 frames, small networks) through Stage 1 (one pre-training epoch) and one Stage 2
rollout (PPO, then the representation updates it is owed), so they check the variant
switches where they live: the networks (nodp, rnn_pred), the replay batches (rnn_pred)
and the agent's schedule (fixedrep).

The BPTT tests compare `sequence_prediction_loss` with independent computations:
a Python loop of single LSTM steps, and separate runs on each episode segment.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import small_config
from lfa_jax import agents
from lfa_jax.agents import actor as actor_lib
from lfa_jax.agents import learner as learner_lib
from lfa_jax.agents import lfa as lfa_agent
from lfa_jax.data.replay import ReplayBuffer
from lfa_jax.envs import toy
from lfa_jax.nets import networks as nets
from lfa_jax.run import layout, loop
from lfa_jax.run import seeds as seeds_lib
from lfa_jax.agents import lfa_losses

REP = ("encoder", "decoder", "predictor")
POLICY = ("actor", "critic")
D = 8  # latent size of small_config
LSTM_HIDDEN = 16
BPTT = 4


def variant_config(variant: str):
  """small_config on the toy env, sized so one rollout owes exactly one representation update."""
  c = small_config()
  c.variant = variant
  c.env_name = "toy"
  c.env.image_size = 24  # 24 -> 12 -> 6 with channels (8, 16); the toy's square (12) still moves
  c.net.lstm_hidden = LSTM_HIDDEN
  c.train.bptt = BPTT
  c.train.pretrain_steps = 64  # 16 steps per env: enough for windows of BPTT + 1 steps
  c.train.pretrain_epochs = 1
  c.train.total_steps = 64 + 32  # Stage 1, then one Stage 2 rollout
  c.train.rep_every = 32  # = num_envs * rollout_len
  c.train.env_workers = 0
  c.train.replay_capacity = 512
  c.eval.episodes = 1
  c.eval.health_frames = 0
  c.log.tensorboard = False
  return c


def snapshot(params: nets.Params) -> nets.Params:
  """A numpy copy of the params, safe to keep across a donating update."""
  return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), params)


def assert_changes(before: nets.Params, after: nets.Params, trained: set) -> None:
  """Every leaf of the `trained` components changed; every leaf of the others is bitwise as it was."""
  for name in REP + POLICY:
    old, new = jax.tree_util.tree_leaves(getattr(before, name)), jax.tree_util.tree_leaves(getattr(after, name))
    assert len(old) == len(new)
    flags = [not np.array_equal(a, np.asarray(b)) for a, b in zip(old, new)]
    if name in trained:
      assert old and all(flags), f"{name}: {flags.count(False)} of {len(flags)} leaves did not change"
    else:
      assert not any(flags), f"{name}: {flags.count(True)} of {len(flags)} leaves changed but should be frozen"


@pytest.fixture(scope="module")
def stages():
  """Per variant, one training loop run: which components changed in Stage 1 and in its one Stage 2 rollout."""
  import tempfile
  out = {}
  with tempfile.TemporaryDirectory() as tmp:
    for variant in ("joint", "nodp", "rnn_pred", "fixedrep"):
      wd = f"{tmp}/{variant}"
      tr = loop.Loop(agents.make_agent, variant_config(variant), wd, progress=False)
      seen = {"batches": [], "pre_metrics": [], "rollouts": [], "acted": []}
      pretrain_step = tr.agent.steps.pretrain_step

      def recording_pretrain(states, batch, active=None, seen=seen, step=pretrain_step):
        seen["batches"].append(jax.tree_util.tree_map(lambda a: np.array(a[0], copy=True), batch))
        states, m = step(states, batch, active=active)
        seen["pre_metrics"].append(jax.device_get(m))
        return states, m
      tr.agent.steps.pretrain_step = recording_pretrain
      actor = tr.agent.runs[0].actor
      collect = actor.collect

      def recording_collect(params, *args, seen=seen, collect=collect, **kwargs):
        seen["acted"].append(snapshot(params))  # the params the rollout is acted with
        rollout = collect(params, *args, **kwargs)
        seen["rollouts"].append(rollout)
        return rollout
      actor.collect = recording_collect
      before = snapshot(seeds_lib.index(tr.state.params, 0))
      summary = tr.run()
      assert summary["env_steps"] == 96 and summary["stage"] == loop.DONE
      final = jax.device_get(seeds_lib.index(tr.state, 0))
      assert len(seen["rollouts"]) == 1 and len(seen["batches"]) >= 1
      learn = [r for r in layout.read_metrics(wd) if "ppo/loss" in r]
      assert len(learn) == 1
      learn_metrics = {k: v for k, v in learn[0].items() if k != "step"}
      out[variant] = dict(config=tr.config, params=final.params, batch=seen["batches"][0], before=before,
                          after_pre=seen["acted"][0], rollout=seen["rollouts"][0],
                          pre_metrics=seen["pre_metrics"][0], learn_metrics=learn_metrics,
                          stage2_rep_steps=int(final.rep_steps) - len(seen["batches"]))
  return out


# ----------------------------------------------------------------------------- what each variant trains


@pytest.mark.parametrize("variant,stage1,stage2", [
    ("joint", {"encoder", "decoder", "predictor"}, {"encoder", "decoder", "predictor", "actor", "critic"}),
    ("nodp", {"encoder", "decoder"}, {"encoder", "decoder", "actor", "critic"}),
    ("rnn_pred", {"encoder", "decoder", "predictor"}, {"encoder", "decoder", "predictor", "actor", "critic"}),
    ("fixedrep", {"encoder", "decoder", "predictor"}, {"actor", "critic"}),
])
def test_which_params_each_stage_trains(stages, variant, stage1, stage2):
  s = stages[variant]
  assert_changes(s["before"], s["after_pre"], stage1)
  assert_changes(s["after_pre"], s["params"], stage2)
  assert s["stage2_rep_steps"] == (0 if variant == "fixedrep" else 1)
  assert ("pred/loss" in s["pre_metrics"]) == (variant != "nodp")
  assert ("rep/loss" in s["learn_metrics"]) == (variant != "fixedrep")
  for name, value in s["learn_metrics"].items():
    assert isinstance(value, (int, float)) and np.isfinite(value), name


@pytest.mark.parametrize("variant", ["joint", "nodp", "rnn_pred", "fixedrep"])
def test_policy_input_and_predictor_shapes(stages, variant):
  s = stages[variant]
  params, rollout = s["params"], s["rollout"]
  spec = params.spec
  t, n = rollout.rewards.shape
  x_dim = D if variant == "nodp" else 2 * D
  assert spec.policy_input_dim == x_dim
  chex.assert_shape(params.actor["MLP_0"]["Dense_0"]["kernel"], (x_dim, 32))
  chex.assert_shape(params.critic["Dense_0"]["kernel"], (x_dim, 32))
  chex.assert_shape(lfa_agent.policy_x(spec, rollout.mu, rollout.zhat), (t, n, x_dim))
  chex.assert_shape([rollout.mu, rollout.zhat], (t, n, D))
  if variant == "nodp":
    assert params.predictor is None
    assert nets.param_counts(params)["predictor"] == 0
    np.testing.assert_array_equal(rollout.zhat, rollout.mu)
  elif variant == "rnn_pred":
    assert spec.recurrent and spec.carry_dim == 2 * 2 * LSTM_HIDDEN
    assert set(params.predictor) == {"lstm_0", "lstm_1", "head"}
    chex.assert_shape(params.predictor["lstm_0"]["ii"]["kernel"], (D + spec.action.size, LSTM_HIDDEN))  # [mu, one-hot]
    chex.assert_shape(params.predictor["lstm_1"]["hi"]["kernel"], (LSTM_HIDDEN, LSTM_HIDDEN))
    chex.assert_shape(params.predictor["head"]["kernel"], (LSTM_HIDDEN, D))
    batch = s["batch"]
    assert isinstance(batch, lfa_losses.SeqRepBatch)
    seqs = lfa_agent.num_sequences(s["config"])
    chex.assert_shape(batch.obs, (seqs, BPTT + 1, 24, 24, 1))
    chex.assert_shape([batch.actions, batch.mask], (seqs, BPTT))
  else:
    assert not spec.recurrent and set(params.predictor) == {"Dense_0", "Dense_1", "Dense_2"}
    assert isinstance(s["batch"], lfa_losses.RepBatch)


def test_rnn_pred_acting_matches_the_sequence_model(stages):
  """zhat acted with the carry threaded by the actor = the LSTM run over the episode so far.

  The rollout starts every env at an episode start; predict_sequence with resets at is_first
  gives, at step j, the estimate of mu_{j+1} from (mu_<=j, a_<=j) of the same episode.
  """
  s = stages["rnn_pred"]
  acted, r = s["after_pre"], s["rollout"]  # the rollout was acted with the params Stage 1 left
  assert r.is_first[0].all()
  to_bt = lambda a: np.swapaxes(a, 0, 1)
  preds = np.asarray(nets.predict_sequence(acted, to_bt(r.mu), to_bt(r.actions), to_bt(r.is_first)))
  preds = np.swapaxes(preds, 0, 1)  # [T, N, D]: estimate of mu[t + 1]
  cont = ~r.is_first[1:]
  assert cont.any()
  np.testing.assert_allclose(r.zhat[1:][cont], preds[:-1][cont], rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(r.zhat[r.is_first], r.mu[r.is_first])


def test_actor_threads_the_carry_across_episode_ends():
  """Episodes of 5 steps inside rollouts of 12, run twice: the carry resets at each episode start
  (act_fn zeroes it where is_first) and carries over between rollouts."""
  c = small_config(lstm_hidden=LSTM_HIDDEN)
  c.variant = "rnn_pred"
  params = nets.init(jax.random.PRNGKey(5), (16, 16, 1), nets.ActionSpec("discrete", 2), c)
  env_fns = [functools.partial(toy.MovingSquareEnv, seed=i, episode_length=5, speed=1, square_size=4,
                               image_size=16) for i in range(2)]
  with actor_lib.Actor(env_fns, learner_lib.make_act_fn(), 12, num_workers=0, latent_dim=D,
                       carry_dim=nets.carry_dim(c)) as actor:
    rollouts = [actor.collect(params, np.float32(0.0), jax.random.PRNGKey(k)) for k in range(2)]
  r = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *[ro._replace(timing=None) for ro in rollouts])
  assert r.is_first[0].all() and r.is_first[5].all() and not r.is_first[12].any()  # an episode spans both
  to_bt = lambda a: np.swapaxes(a, 0, 1)
  preds = np.swapaxes(np.asarray(nets.predict_sequence(params, to_bt(r.mu), to_bt(r.actions), to_bt(r.is_first))),
                      0, 1)
  cont = ~r.is_first[1:]
  np.testing.assert_allclose(r.zhat[1:][cont], preds[:-1][cont], rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(r.zhat[r.is_first], r.mu[r.is_first])
  assert np.all(r.final_values[r.truncated] != 0)  # the bootstrap at each episode cut ran (with the carry)
  with pytest.raises(ValueError, match="carry"):
    learner_lib.make_act_fn()(params, r.obs[0], r.mu[0], r.actions[0], r.is_first[0], np.float32(0.0),
                              jax.random.PRNGKey(0))


# ----------------------------------------------------------------------------- rnn_pred: truncated BPTT


@pytest.fixture(scope="module")
def rnn_params() -> nets.Params:
  c = small_config(lstm_hidden=LSTM_HIDDEN)
  c.variant = "rnn_pred"
  return nets.init(jax.random.PRNGKey(3), (16, 16, 1), nets.ActionSpec("discrete", 3), c)


def sequences(batch: int = 2, length: int = 6, seed: int = 0):
  rng = np.random.default_rng(seed)
  mu = rng.normal(size=(batch, length + 1, D)).astype(np.float32)
  actions = rng.integers(0, 3, (batch, length)).astype(np.int32)
  return mu, actions


def test_predict_sequence_equals_a_loop_of_steps(rnn_params):
  mu, actions = sequences()
  reset = np.zeros(mu[:, :-1].shape[:2], bool)
  reset[:, 0] = True
  reset[1, 3] = True
  got = nets.predict_sequence(rnn_params, jnp.asarray(mu[:, :-1]), jnp.asarray(actions), jnp.asarray(reset))
  chex.assert_shape(got, (2, 6, D))
  carry = nets.initial_carry(rnn_params.spec, 2)
  for t in range(6):
    carry = jnp.where(reset[:, t:t + 1], 0.0, carry)
    carry, want = nets.predict_step(rnn_params, carry, jnp.asarray(mu[:, t]), jnp.asarray(actions[:, t]))
    np.testing.assert_allclose(got[:, t], want, rtol=1e-5, atol=1e-6)


def test_sequence_loss_masks_and_resets_at_episode_ends(rnn_params):
  """A sequence crossing an episode end = two independent sequences, one per episode."""
  mu, actions = sequences(batch=1, length=6)
  k = 3  # obs k starts a new episode: pair (k-1, k) is masked, the carry restarts at step k
  mask = np.ones((1, 6), np.float32)
  mask[0, k - 1] = 0.0
  loss, metrics = lfa_losses.sequence_prediction_loss(rnn_params, jnp.asarray(mu), jnp.asarray(actions),
                                                      jnp.asarray(mask))
  chex.assert_shape(loss, ())
  errs = []
  for lo, hi in ((0, k - 1), (k, 6)):  # pair ranges of each episode, each run from a zero carry
    seg_mu = jnp.asarray(mu[:, lo:hi + 1])
    reset = np.zeros((1, hi - lo), bool)
    reset[:, 0] = True
    pred = nets.predict_sequence(rnn_params, seg_mu[:, :-1], jnp.asarray(actions[:, lo:hi]), jnp.asarray(reset))
    errs.append(np.sum((np.asarray(pred) - mu[:, lo + 1:hi + 1]) ** 2, axis=-1))
  want = np.concatenate(errs, axis=1).mean()
  np.testing.assert_allclose(loss, want, rtol=1e-5)
  np.testing.assert_allclose(metrics["pred/loss"], want, rtol=1e-5)

  # Nothing from the first episode reaches the second: perturbing its inputs leaves the loss
  # terms of the second episode alone, and the masked pair's target does not matter.
  mu2 = mu.copy()
  mu2[0, :k] += 5.0
  actions2 = actions.copy()
  actions2[0, :k] = (actions2[0, :k] + 1) % 3
  second = np.zeros_like(mask)
  second[0, k:] = 1.0
  l_a, _ = lfa_losses.sequence_prediction_loss(rnn_params, jnp.asarray(mu), jnp.asarray(actions), jnp.asarray(second))
  l_b, _ = lfa_losses.sequence_prediction_loss(rnn_params, jnp.asarray(mu2), jnp.asarray(actions2),
                                               jnp.asarray(second))
  np.testing.assert_allclose(l_a, l_b, rtol=1e-6)


def test_sequence_loss_gradient_reaches_every_lstm_param_through_time(rnn_params):
  mu, actions = sequences()
  mask = np.ones((2, 6), np.float32)
  mask[0, 2] = 0.0

  def loss_fn(predictor, mu):
    return lfa_losses.sequence_prediction_loss(rnn_params.replace(predictor=predictor), mu, jnp.asarray(actions),
                                               jnp.asarray(mask))[0]

  g_params, g_mu = jax.grad(loss_fn, argnums=(0, 1))(rnn_params.predictor, jnp.asarray(mu))
  chex.assert_trees_all_equal_shapes(g_params, rnn_params.predictor)
  for path, g in jax.tree_util.tree_flatten_with_path(g_params)[0]:
    assert np.all(np.isfinite(g)) and np.any(np.asarray(g) != 0), jax.tree_util.keystr(path)
  # The target mu_{t+1} is stop-gradient: the last latent is only a target, so it gets no gradient.
  np.testing.assert_array_equal(g_mu[:, -1], 0.0)

  # Backprop through time: the last estimate depends on the first input, unless a reset lies between.
  def last_pred(mu0, reset):
    z = jnp.asarray(mu[:, :-1]).at[:, 0].set(mu0)
    return jnp.sum(nets.predict_sequence(rnn_params, z, jnp.asarray(actions), reset)[:, -1])

  no_reset = jnp.zeros((2, 6), bool).at[:, 0].set(True)
  assert np.all(np.abs(jax.grad(last_pred)(jnp.asarray(mu[:, 0]), no_reset)) > 0)
  np.testing.assert_array_equal(jax.grad(last_pred)(jnp.asarray(mu[:, 0]), no_reset.at[:, 4].set(True)), 0.0)


def test_representation_update_trains_the_lstm_only_in_the_rep_group(rnn_params):
  c = small_config(lstm_hidden=LSTM_HIDDEN)
  c.variant = "rnn_pred"
  learner = learner_lib.Learner(c)
  params = jax.tree_util.tree_map(jnp.array, rnn_params)
  state = learner_lib.init_state(jax.random.PRNGKey(0), params, c)
  rng = np.random.default_rng(0)
  mask = np.ones((2, BPTT), np.float32)
  mask[1, 1] = 0.0
  batch = lfa_losses.SeqRepBatch(rng.integers(0, 256, (2, BPTT + 1, 16, 16, 1)).astype(np.uint8),
                                 rng.integers(0, 3, (2, BPTT)).astype(np.int32), mask)
  before = snapshot(state.params)
  state, metrics = learner.pretrain_step(state, batch)
  chex.assert_shape(metrics["pred/loss"], ())
  assert_changes(before, state.params, {"encoder", "decoder", "predictor"})
  assert int(metrics["nonfinite"]) == 0 and np.isfinite(metrics["pred/loss"])


# ----------------------------------------------------------------------------- replay sequences


def _stamped_buffer(episode_lengths, steps: int):
  """A buffer of 24 slots per stream; obs[..., 0, 0, 0] is the step, obs[..., 0, 1, 0] the stream."""
  n = len(episode_lengths)
  buf = ReplayBuffer(n * 24)
  t = np.arange(steps)
  obs = np.zeros((steps, n, 2, 2, 1), np.uint8)
  obs[:, :, 0, 0, 0] = t[:, None]
  obs[:, :, 0, 1, 0] = np.arange(n)[None]
  is_first = np.stack([t % length == 0 for length in episode_lengths], axis=1)
  buf.add(obs, np.zeros((steps, n), np.int32), is_first)
  return buf


def test_sample_sequences_are_consecutive_and_masked_at_episode_starts():
  lengths = np.array([5, 7])
  buf = _stamped_buffer(lengths, 40)  # 40 steps into 24 slots: the ring has wrapped
  obs, actions, mask = buf.sample_sequences(np.random.default_rng(0), 200, BPTT)
  chex.assert_shape(obs, (200, BPTT + 1, 2, 2, 1))
  chex.assert_shape([actions, mask], (200, BPTT))
  stamp, stream = obs[:, :, 0, 0, 0].astype(int), obs[:, :, 0, 1, 0].astype(int)
  assert np.all(stream == stream[:, :1]) and set(stream[:, 0]) == {0, 1}
  np.testing.assert_array_equal(np.diff(stamp, axis=1), 1)  # consecutive, never across the write position
  assert stamp.min() >= 40 - 24 and stamp.max() <= 39  # only stored steps
  starts_episode = stamp[:, 1:] % lengths[stream[:, :1]] == 0
  np.testing.assert_array_equal(mask, (~starts_episode).astype(np.float32))
  assert (mask == 0).any() and (mask == 1).any()


def test_iterate_sequence_epoch_covers_each_transition_once():
  buf = _stamped_buffer((100, 100), 24)
  seen = []
  for obs, _, mask in buf.iterate_sequence_epoch(np.random.default_rng(1), 2, BPTT):
    chex.assert_shape(obs, (2, BPTT + 1, 2, 2, 1))
    np.testing.assert_array_equal(mask, 1.0)  # step 0 is the only episode start, never a successor
    seen.append(obs[:, :-1, 0, 0, 0] + 100 * obs[:, :-1, 0, 1, 0].astype(int))
  # 24 steps per stream: 5 windows of 4 transitions from any offset in [0, 4), 10 in all, batches of 2
  transitions = np.concatenate(seen).ravel()
  assert transitions.size == 2 * 5 * BPTT
  assert np.unique(transitions).size == transitions.size


def test_rnn_pred_schedule_checks():
  c = variant_config("rnn_pred")
  c.train.pretrain_steps = 4 * BPTT  # 4 steps per env, fewer than BPTT + 1
  with pytest.raises(ValueError, match="bptt"):
    lfa_agent.check_schedule(c)
  lfa_agent.check_schedule(variant_config("rnn_pred"))
  assert lfa_agent.num_sequences(variant_config("rnn_pred")) == max(1, 8 // BPTT)
  buf = ReplayBuffer(16)
  buf.add(np.zeros((3, 2, 2, 2, 1), np.uint8), np.zeros((3, 2), np.int32), np.zeros((3, 2), bool))
  with pytest.raises(ValueError, match="stored steps"):
    buf.sample_sequences(np.random.default_rng(0), 1, BPTT)
  assert nets.make_spec((16, 16, 1), nets.ActionSpec("discrete", 3), small_config()).carry_dim == 0
  assert nets.carry_dim(c) == 2 * 2 * LSTM_HIDDEN
