"""Seeds as a leading axis: seed s inside a multi-seed run equals seed s run alone, for each seed_exec."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax import checkpoint as ckpt_lib
from lfa_jax import metrics, multiseed, trainer
from lfa_jax.config import load_config_file

SEEDS = (0, 42)
ALONE = 1  # compare the second seed, so an indexing slip cannot pass as seed 0
# Float tolerance: vmap / lax.map may reorder reductions; 'loop' runs the single-seed jit itself.
RTOL, ATOL = 1e-4, 1e-5
# Per-step timings and throughputs differ between runs by nature.
UNTIMED = ("time/", "wall_s", "steps_per_s", "pretrain/epoch_s")


def _tiny(seed=SEEDS[ALONE]):
  """The smoke config cut to 3 rollouts: 1 pre-training epoch, then 2 PPO and 4 representation updates."""
  c = load_config_file("smoke")
  c.seed = seed
  c.net.channels = (8, 16)  # smaller than smoke's: compiles are what this file spends
  c.net.hidden = 32
  c.train.total_steps = 1536
  c.train.pretrain_steps = 512
  c.train.pretrain_epochs = 1
  c.train.rep_every = 256
  c.eval.every = 1024
  c.eval.episodes = 2
  c.log.checkpoint_every = 100_000
  return c


def _record(actor, into):
  collect = actor.collect

  def recording(*args, **kwargs):
    rollout = collect(*args, **kwargs)
    into.append(rollout)
    return rollout
  actor.collect = recording


def _untimed(records):
  return [{k: v for k, v in r.items() if not k.startswith(UNTIMED)} for r in records]


def _close(a, b, what):
  a, b = np.asarray(a), np.asarray(b)
  assert a.shape == b.shape and a.dtype == b.dtype, what
  if a.dtype.kind in "biu":
    np.testing.assert_array_equal(a, b, err_msg=what)
  else:
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL, err_msg=what)


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
  """Seed 42 trained by the single-seed trainer: its final state, rollouts and metrics."""
  wd = tmp_path_factory.mktemp("alone")
  tr = trainer.Trainer(_tiny(), str(wd), progress=False)
  rollouts = []
  _record(tr.actor, rollouts)
  tr.run()
  return {"state": jax.device_get(tr.state), "rollouts": rollouts, "metrics": metrics.read_metrics(wd)}


@pytest.mark.parametrize("seed_exec", multiseed.SEED_EXECS)
def test_seed_inside_a_multiseed_run_equals_it_alone(alone, tmp_path, seed_exec):
  wd = tmp_path / "multi"
  tr = multiseed.MultiSeedTrainer(_tiny(seed=SEEDS[0]), SEEDS, str(wd), progress=False, seed_exec=seed_exec)
  assert tr.learner.seed_exec == seed_exec
  rollouts = []
  _record(tr.runs[ALONE].actor, rollouts)
  summary = tr.run()
  assert summary["env_steps"] == 1536 and summary["seeds"] == list(SEEDS)

  assert len(rollouts) == len(alone["rollouts"]) == 2
  for k, (got, want) in enumerate(zip(rollouts, alone["rollouts"])):
    for field in ("obs", "actions", "rewards", "is_first", "logp", "values", "mu", "zhat", "last_value"):
      _close(getattr(got, field), getattr(want, field), f"rollout {k} {field}")

  state = jax.device_get(multiseed.index(tr.states, ALONE))
  flat_got = jax.tree_util.tree_leaves_with_path(state)
  flat_want = dict(jax.tree_util.tree_leaves_with_path(alone["state"]))
  assert len(flat_got) == len(flat_want)
  for path, leaf in flat_got:
    _close(leaf, flat_want[path], jax.tree_util.keystr(path))
  assert int(state.rep_steps) == 7 + 4 and int(state.ppo_steps) == 2  # 7 pre-training batches, 4 joint updates

  got = _untimed(metrics.read_metrics(wd / f"seed_{SEEDS[ALONE]}"))
  want = _untimed(alone["metrics"])
  assert [sorted(r) for r in got] == [sorted(r) for r in want]
  for r, w in zip(got, want):
    for key in w:
      _close(r[key], w[key], f"metric {key} at step {w['step']}")

  # Seed 0 is a different run, not a copy of seed 42.
  enc = jax.tree_util.tree_leaves(jax.device_get(tr.states.params.encoder))
  assert not all(np.array_equal(a[0], a[1]) for a in enc)
  if seed_exec == "loop":
    _check_workdir(wd, state)


def _check_workdir(wd, state):
  """Checkpoints hold every seed; seed i loads alone; resuming with other seeds is refused."""
  assert json.loads((wd / multiseed.SEEDS_FILE).read_text())["seeds"] == list(SEEDS)
  summary = json.loads((wd / multiseed.SUMMARY_FILE).read_text())
  assert summary["env_steps"] == 1536 and summary["wall_s"] > 0
  assert set(summary["last_eval"]) == {str(s) for s in SEEDS}
  checkpointer = ckpt_lib.Checkpointer(wd, create=False)
  latest = checkpointer.latest_step()
  checkpointer.close()
  agent = multiseed.load_seed_agent(wd, ALONE, step=latest)  # the final state (the best may be earlier)
  assert agent.config.seed == SEEDS[ALONE]
  for a, b in zip(jax.tree_util.tree_leaves(agent.params), jax.tree_util.tree_leaves(state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert agent.eval_seeds(2, "select") == trainer.eval_env_seeds(_tiny())
  with pytest.raises(ckpt_lib.CheckpointError, match="out of range"):
    multiseed.load_seed_agent(wd, 2)
  with pytest.raises(ckpt_lib.CheckpointError, match="holds seeds"):
    multiseed.MultiSeedTrainer(_tiny(seed=0), (0, 7), str(wd), progress=False)
  # Resuming a finished run restores every seed and trains no further.
  again = multiseed.MultiSeedTrainer(_tiny(seed=0), SEEDS, str(wd), progress=False)
  assert again.env_steps == 1536 and again.resumed_from is not None
  restored = jax.device_get(multiseed.index(again.states, ALONE))
  for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert again.runs[ALONE].replay.num_valid_pairs > 0
  again.run()


@pytest.mark.parametrize("seed_exec", multiseed.SEED_EXECS)
def test_inactive_seed_keeps_its_state(seed_exec, small_params, batches, action_specs):
  from conftest import small_config
  from lfa_jax import learner as learner_lib
  cfg = small_config(q_head=True)
  spec = action_specs["discrete"]
  states = multiseed.stack([
      learner_lib.init_state(jax.random.PRNGKey(s), jax.tree_util.tree_map(jnp.array, small_params["discrete"]), cfg)
      for s in (1, 2)])
  before = jax.device_get(states)
  ml = multiseed.MultiLearner(cfg, 2, seed_exec)
  batch = multiseed.np_stack([batches.rep(spec), batches.rep(spec)])
  states, m = ml.pretrain_step(states, batch, np.array([True, False]))
  after = jax.device_get(states)
  assert int(after.rep_steps[0]) == 1 and int(after.rep_steps[1]) == 0
  for a, b in zip(jax.tree_util.tree_leaves(after), jax.tree_util.tree_leaves(before)):
    np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[1])
  assert not all(np.array_equal(np.asarray(a)[0], np.asarray(b)[0]) for a, b in
                 zip(jax.tree_util.tree_leaves(after.params.encoder), jax.tree_util.tree_leaves(before.params.encoder)))
  assert np.shape(m["rep/loss"]) == (2,)


def test_bad_seeds_and_variants_are_errors(tmp_path):
  with pytest.raises(ValueError, match="duplicate seed"):
    multiseed.check_seeds([0, 42, 0])
  with pytest.raises(ValueError, match="not an integer"):
    multiseed.check_seeds(["x"])
  with pytest.raises(ValueError, match="at least one seed"):
    multiseed.check_seeds([])
  with pytest.raises(ValueError, match="unknown variant"):
    multiseed.check_variant("jiont")
  with pytest.raises(ValueError, match="seed_exec"):
    multiseed.resolve_seed_exec("pmap")
  assert multiseed.resolve_seed_exec("auto", "cpu") == "loop"
  assert multiseed.resolve_seed_exec("auto", "gpu") == "vmap"
  with pytest.raises(ValueError, match="duplicate seed"):
    multiseed.MultiSeedTrainer(_tiny(), (42, 42), str(tmp_path / "dup"), progress=False)
  assert not (tmp_path / "dup").exists()  # refused before anything is written


@pytest.mark.slow
def test_rnn_pred_seed_inside_a_multiseed_run_equals_it_alone(tmp_path):
  """rnn_pred plugs in through the same pieces: LSTM carry in the actor, BPTT sequences from the replay."""
  def cfg(seed):
    c = _tiny(seed)
    c.variant = "rnn_pred"
    c.net.lstm_hidden = 16
    c.train.bptt = 8
    return c
  single = trainer.Trainer(cfg(SEEDS[ALONE]), str(tmp_path / "alone"), progress=False)
  single.run()
  multi = multiseed.MultiSeedTrainer(cfg(SEEDS[0]), SEEDS, str(tmp_path / "multi"), progress=False, seed_exec="vmap")
  multi.run()
  got = jax.device_get(multiseed.index(multi.states, ALONE))
  want = jax.device_get(single.state)
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)):
    _close(a, b, jax.tree_util.keystr(path))
  assert int(got.rep_steps) > 0
  got_m = _untimed(metrics.read_metrics(tmp_path / "multi" / f"seed_{SEEDS[ALONE]}"))
  want_m = _untimed(metrics.read_metrics(tmp_path / "alone"))
  assert [sorted(r) for r in got_m] == [sorted(r) for r in want_m]


class _NoBar:
  def update(self, n):
    pass

  def set_postfix_str(self, s):
    pass


def test_stage1_resumes_mid_epoch_from_its_checkpoints_exactly(tmp_path):
  """A crash in the lockstep pre-training (no stop checkpoint, as kill -9) resumes from the last
  log.pretrain_checkpoint_every checkpoint; every seed ends Stage 1 as in an uninterrupted run."""
  c = _tiny(seed=SEEDS[0])
  c.train.pretrain_epochs = 2
  c.log.pretrain_checkpoint_every = 4

  def stage1(wd, crash_after=None):
    tr = multiseed.MultiSeedTrainer(c, SEEDS, str(wd), progress=False, seed_exec="loop")
    if crash_after is not None:
      step, calls = tr.learner.pretrain_step, [0]

      def crashing(*args):
        calls[0] += 1
        if calls[0] > crash_after:
          raise RuntimeError("simulated crash")
        return step(*args)
      tr.learner.pretrain_step = crashing
    try:
      tr._stage1(trainer._StopFlag(), _NoBar())
      return tr.host, jax.device_get(tr.states)
    finally:
      tr._close_runs()
      tr.checkpointer.close()

  host, ref = stage1(tmp_path / "ref")
  assert host["stage"] == "joint" and host["pretrain_updates"] > 6
  with pytest.raises(RuntimeError, match="simulated crash"):
    stage1(tmp_path / "run", crash_after=6)  # in epoch 1, after the checkpoint at update 4
  host2, got = stage1(tmp_path / "run")
  assert host2["pretrain_updates"] == host["pretrain_updates"]
  for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for s in SEEDS:
    want = _untimed(metrics.read_metrics(tmp_path / "ref" / f"seed_{s}"))
    assert _untimed(metrics.read_metrics(tmp_path / "run" / f"seed_{s}")) == want
    assert [r["pretrain/epoch"] for r in want if "pretrain/epoch" in r] == [1, 2]
