"""Seeds as a leading axis (`lfa_jax.run.seeds`): seed s of a multi-seed run of the training loop equals
a run of seed s alone, for each seed_exec; the workdir layout of several seeds; resuming them."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax import agents
from lfa_jax import config as config_lib
from lfa_jax.agents import lfa as lfa_agent
from lfa_jax.presets import load_config_file
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluation, export
from lfa_jax.run import layout, loop
from lfa_jax.run import seeds as seeds_lib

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


def _loop(config, workdir, seeds=None, seed_exec=None) -> loop.Loop:
  return loop.Loop(agents.make_agent, config, str(workdir), seeds, progress=False, seed_exec=seed_exec)


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
  """Seed 42 trained alone (S = 1, the single-seed jit): its final state, rollouts and metrics."""
  wd = tmp_path_factory.mktemp("alone")
  tr = _loop(_tiny(), wd, seed_exec="loop")
  assert tr.seeds == [SEEDS[ALONE]]
  rollouts = []
  _record(tr.agent.runs[0].actor, rollouts)
  tr.run()
  return {"state": jax.device_get(seeds_lib.index(tr.state, 0)), "rollouts": rollouts,
          "metrics": layout.read_metrics(wd)}


@pytest.mark.parametrize("seed_exec", seeds_lib.SEED_EXECS)
def test_seed_inside_a_multiseed_run_equals_it_alone(alone, tmp_path, seed_exec):
  wd = tmp_path / "multi"
  tr = _loop(_tiny(seed=SEEDS[0]), wd, SEEDS, seed_exec=seed_exec)
  assert tr.seed_exec == seed_exec and tr.agent.steps.seed_exec == seed_exec
  rollouts = []
  _record(tr.agent.runs[ALONE].actor, rollouts)
  summary = tr.run()
  assert summary["env_steps"] == 1536 and summary["seeds"] == list(SEEDS)

  assert len(rollouts) == len(alone["rollouts"]) == 2
  for k, (got, want) in enumerate(zip(rollouts, alone["rollouts"])):
    for field in ("obs", "actions", "rewards", "is_first", "logp", "values", "mu", "zhat", "last_value"):
      _close(getattr(got, field), getattr(want, field), f"rollout {k} {field}")

  state = jax.device_get(seeds_lib.index(tr.state, ALONE))
  flat_got = jax.tree_util.tree_leaves_with_path(state)
  flat_want = dict(jax.tree_util.tree_leaves_with_path(alone["state"]))
  assert len(flat_got) == len(flat_want)
  for path, leaf in flat_got:
    _close(leaf, flat_want[path], jax.tree_util.keystr(path))
  assert int(state.rep_steps) == 7 + 4 and int(state.ppo_steps) == 2  # 7 pre-training batches, 4 joint updates

  got = _untimed(layout.read_metrics(wd, seed=SEEDS[ALONE]))
  want = _untimed(alone["metrics"])
  assert [sorted(r) for r in got] == [sorted(r) for r in want]
  for r, w in zip(got, want):
    for key in w:
      _close(r[key], w[key], f"metric {key} at step {w['step']}")

  # Seed 0 is a different run, not a copy of seed 42.
  enc = jax.tree_util.tree_leaves(jax.device_get(tr.state.params.encoder))
  assert not all(np.array_equal(a[0], a[1]) for a in enc)
  if seed_exec == "loop":
    _check_workdir(wd, state)


def _check_workdir(wd, state):
  """Checkpoints hold every seed; seed i loads alone; resuming with other seeds is refused."""
  assert json.loads((wd / layout.SEEDS_FILE).read_text())["seeds"] == list(SEEDS)
  assert layout.read_seeds(wd) == list(SEEDS)
  summary = json.loads((wd / layout.SUMMARY_FILE).read_text())
  assert summary["env_steps"] == 1536 and summary["wall_s"] > 0
  assert set(summary["last_eval"]) == {str(s) for s in SEEDS}
  for s in SEEDS:  # each seed's own config and log
    assert json.loads((layout.seed_dir(wd, s) / "config.json").read_text())["seed"] == s
    assert layout.metrics_path(wd, s).exists()
  assert not list(wd.glob("seed_*/checkpoints"))  # one stacked checkpoint at the top
  checkpointer = ckpt_lib.Checkpointer(wd, create=False)
  latest = checkpointer.latest_step()
  checkpointer.close()
  config, params, source = layout.load_params(agents, wd, ALONE, step=latest)  # the final state (the best may be earlier)
  assert config.seed == SEEDS[ALONE] and f"seed {SEEDS[ALONE]}" in source
  for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(state.params), strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  agent = export.load_agent(agents, wd, step=latest, seed_index=ALONE)
  assert agent.config.seed == SEEDS[ALONE]
  for a, b in zip(jax.tree_util.tree_leaves(agent.params), jax.tree_util.tree_leaves(state.params), strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert agent.eval_seeds(2, "select") == evaluation.env_seeds(_tiny(), "select")
  with pytest.raises(ckpt_lib.CheckpointError, match="out of range"):
    layout.load_params(agents, wd, 2)
  with pytest.raises(ckpt_lib.CheckpointError, match="holds seeds"):
    _loop(_tiny(seed=0), wd, (0, 7))
  # Resuming a finished run restores every seed and trains no further.
  again = _loop(_tiny(seed=0), wd, SEEDS)
  assert again.env_steps == 1536 and again.resumed_from is not None and again.host["stage"] == loop.DONE
  restored = jax.device_get(seeds_lib.index(again.state, ALONE))
  for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert again.agent.runs[ALONE].replay.num_valid_pairs > 0
  assert again.run()["env_steps"] == 1536


@pytest.mark.parametrize("seed_exec", seeds_lib.SEED_EXECS)
def test_inactive_seed_keeps_its_state(seed_exec, small_params, batches, action_specs):
  from conftest import small_config
  from lfa_jax.agents import learner as learner_lib
  from lfa_jax.rl import frozen as frozen_lib
  cfg = small_config(q_head=True)
  spec = action_specs["discrete"]
  states = seeds_lib.stack([
      learner_lib.init_state(jax.random.PRNGKey(s), jax.tree_util.tree_map(jnp.array, small_params["discrete"]), cfg)
      for s in (1, 2)])
  before = jax.device_get(states)
  frozen = frozen_lib.freeze_config(cfg)
  steps = seeds_lib.SeedSteps(2, seed_exec)
  pretrain_step = steps.step(lambda s, b: learner_lib.rep_step(s, b, None, frozen))
  assert steps.seed_exec == seed_exec
  batch = seeds_lib.np_stack([batches.rep(spec), batches.rep(spec)])
  with pytest.raises(ValueError, match="active must be bool"):
    steps.active(np.array([True, False, True]))
  with pytest.raises(ValueError, match="active must be bool"):
    pretrain_step(states, batch, active=np.array([True]))
  states, m = pretrain_step(states, batch, active=np.array([True, False]))
  after = jax.device_get(states)
  assert int(after.rep_steps[0]) == 1 and int(after.rep_steps[1]) == 0
  for a, b in zip(jax.tree_util.tree_leaves(after), jax.tree_util.tree_leaves(before)):
    np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[1])
  assert not all(np.array_equal(np.asarray(a)[0], np.asarray(b)[0]) for a, b in
                 zip(jax.tree_util.tree_leaves(after.params.encoder), jax.tree_util.tree_leaves(before.params.encoder)))
  assert np.shape(m["rep/loss"]) == (2,)


def test_bad_seeds_and_variants_are_errors(tmp_path):
  with pytest.raises(ValueError, match="duplicate seed"):
    seeds_lib.check_seeds([0, 42, 0])
  with pytest.raises(ValueError, match="not an integer"):
    seeds_lib.check_seeds(["x"])
  with pytest.raises(ValueError, match="at least one seed"):
    seeds_lib.check_seeds([])
  assert seeds_lib.check_seeds(["0", " 42", 7]) == [0, 42, 7]
  bad = _tiny()
  bad.variant = "jiont"
  with pytest.raises(ValueError, match="unknown variant"):
    config_lib.validate(bad)
  with pytest.raises(ValueError, match="unknown variant"):
    loop.train(agents.make_agent, bad, str(tmp_path / "variant"), seeds=SEEDS, progress=False)
  assert not (tmp_path / "variant").exists()
  with pytest.raises(ValueError, match="seed_exec"):
    seeds_lib.resolve_seed_exec("pmap")
  assert seeds_lib.resolve_seed_exec("auto", "cpu") == "loop"
  assert seeds_lib.resolve_seed_exec("auto", "gpu") == "vmap"
  with pytest.raises(ValueError, match="duplicate seed"):
    loop.train(agents.make_agent, _tiny(), str(tmp_path / "dup"), seeds=(42, 42), progress=False)
  assert not (tmp_path / "dup").exists()  # refused before anything is written
  with pytest.raises(ValueError, match="seed_exec"):
    loop.train(agents.make_agent, _tiny(), str(tmp_path / "exec"), seeds=SEEDS, progress=False, seed_exec="pmap")
  assert not (tmp_path / "exec").exists()


@pytest.mark.slow
def test_rnn_pred_seed_inside_a_multiseed_run_equals_it_alone(tmp_path):
  """rnn_pred plugs in through the same pieces: LSTM carry in the actor, BPTT sequences from the replay."""
  def cfg(seed):
    c = _tiny(seed)
    c.variant = "rnn_pred"
    c.net.lstm_hidden = 16
    c.train.bptt = 8
    return c
  single = _loop(cfg(SEEDS[ALONE]), tmp_path / "alone", seed_exec="loop")
  single.run()
  multi = _loop(cfg(SEEDS[0]), tmp_path / "multi", SEEDS, seed_exec="vmap")
  multi.run()
  got = jax.device_get(seeds_lib.index(multi.state, ALONE))
  want = jax.device_get(seeds_lib.index(single.state, 0))
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)):
    _close(a, b, jax.tree_util.keystr(path))
  assert int(got.rep_steps) > 0
  got_m = _untimed(layout.read_metrics(tmp_path / "multi", seed=SEEDS[ALONE]))
  want_m = _untimed(layout.read_metrics(tmp_path / "alone"))
  assert [sorted(r) for r in got_m] == [sorted(r) for r in want_m]


class _NoBar:
  def update(self, n):
    pass

  def set_postfix_str(self, s):
    pass


def _run_stages(tr: loop.Loop, names) -> None:
  """Runs the loop's stages named `names` from the one it is at, as `Loop.run` does, without closing it."""
  stop = loop.StopFlag()
  for stage in tr._stages:  # pylint: disable=protected-access
    if stage.name not in names or tr.host["stage"] != stage.name:
      continue
    if not tr._run_stage(stage, stop, _NoBar()):  # pylint: disable=protected-access
      break


def test_stage1_resumes_mid_epoch_from_its_checkpoints_exactly(tmp_path):
  """A crash in the lockstep pre-training (no stop checkpoint, as kill -9) resumes from the last
  log.pretrain_checkpoint_every checkpoint; every seed ends Stage 1 as in an uninterrupted run."""
  c = _tiny(seed=SEEDS[0])
  c.train.pretrain_epochs = 2
  c.log.pretrain_checkpoint_every = 4

  def stage1(wd, crash_after=None):
    tr = _loop(c, wd, SEEDS, seed_exec="loop")
    if crash_after is not None:
      step, calls = tr.agent.steps.pretrain_step, [0]

      def crashing(*args, **kwargs):
        calls[0] += 1
        if calls[0] > crash_after:
          raise RuntimeError("simulated crash")
        return step(*args, **kwargs)
      tr.agent.steps.pretrain_step = crashing
    try:
      _run_stages(tr, (lfa_agent.STAGE_COLLECT, lfa_agent.STAGE_PRETRAIN))
      return dict(tr.host, **tr.agent.host), jax.device_get(tr.state)
    finally:
      tr._close()  # pylint: disable=protected-access

  host, ref = stage1(tmp_path / "ref")
  assert host["stage"] == lfa_agent.STAGE_JOINT and host["pretrain_updates"] > 6
  with pytest.raises(RuntimeError, match="simulated crash"):
    stage1(tmp_path / "run", crash_after=6)  # in epoch 1, after the checkpoint at update 4
  host2, got = stage1(tmp_path / "run")
  assert host2["pretrain_updates"] == host["pretrain_updates"]
  for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for s in SEEDS:
    want = _untimed(layout.read_metrics(tmp_path / "ref", seed=s))
    assert _untimed(layout.read_metrics(tmp_path / "run", seed=s)) == want
    assert [r["pretrain/epoch"] for r in want if "pretrain/epoch" in r] == [1, 2]
