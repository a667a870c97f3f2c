"""`sac_stack` in the training loop: every vector step goes to the replay, with one update per sac.update_every steps.

The networks, losses and update are `lfa_jax.baselines.sac_stack`'s. The first
sac.learning_starts steps take uniform random actions and no updates. One step of
the loop's stage is train.rollout_len vector steps (the logging granularity); the
seeds step together, and each update serves all of them at once.
"""

from __future__ import annotations

import time
from typing import Sequence

import jax
import numpy as np

from lfa_jax import learner as learner_lib
from lfa_jax import rl
from lfa_jax.agents import stack
from lfa_jax.baselines import framestack
from lfa_jax.baselines import sac_stack as core
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib

ALGO = core.ALGO
STAGE = "train"


def build_state(config):
  """A fresh single-seed train state of `config` (for restoring a checkpoint)."""
  from lfa_jax.baselines import common
  return core.build(config, common.stack_obs_shape(config), common.action_space_of(config))


class Agent:
  """sac_stack over `seeds` in lockstep (the `lfa_jax.run.loop.Agent` interface)."""

  algo = ALGO

  def __init__(self, config, seeds: Sequence[int], seed_exec: str):
    if config.algo != ALGO:
      raise ValueError(f"the {ALGO} agent trains algo {ALGO!r}, the config says {config.algo!r}")
    self.config = config
    self.configs = [seeds_lib.seed_config(config, s) for s in seeds]
    self.n = len(self.configs)
    cfg = rl.freeze_config(config)
    self.steps = seeds_lib.SeedSteps(self.n, seed_exec, update=lambda s, b: core.update_step(s, b, cfg))
    self.runs = stack.make_seeds(self.configs)
    spec = self.runs[0].action_spec
    t = config.train
    self.replays = [framestack.StackReplay(int(t.replay_capacity), int(t.num_envs), run.vec.obs_shape, run.k,
                                           () if spec.discrete else (spec.size,),
                                           np.int32 if spec.discrete else np.float32) for run in self.runs]
    self.host = {"iterations": 0}

  def init_state(self):
    run = self.runs[0]
    state = seeds_lib.stack([core.build(c, run.obs_shape, run.vec.single_action_space) for c in self.configs])
    for r, replay in zip(self.runs, self.replays):
      replay.start(r.reset())
    return state

  def stages(self) -> list[loop.Stage]:
    t = self.config.train
    return [loop.Stage(STAGE, self._iteration, lambda steps: steps >= t.total_steps,
                       save_every=int(self.config.log.checkpoint_every), evaluates=True)]

  def params(self, state) -> list:
    return seeds_lib.unstack(state.params, self.n)

  def evaluate(self, state, seed_set: str = "select") -> list[np.ndarray]:
    return [run.evaluate(core.act_deterministic, p, seed_set) for run, p in zip(self.runs, self.params(state))]

  def on_evaluate(self, state, env_steps: int) -> list[dict]:
    return [{} for _ in self.runs]

  def state_dict(self) -> dict:
    return {"shared": dict(self.host), "per_seed": [{"rng": r.rng.bit_generator.state} for r in self.runs]}

  def load_state_dict(self, state: dict) -> None:
    self.host.update(state["shared"])
    for run, h in zip(self.runs, state["per_seed"]):
      run.rng.bit_generator.state = h["rng"]

  def replay_state(self) -> list[dict]:
    return [replay.state_dict() for replay in self.replays]

  def load_replay_state(self, replays) -> None:
    for replay, r in zip(self.replays, replays):
      replay.load_state_dict(r)

  def close(self) -> None:
    for run in self.runs:
      run.close()

  def _iteration(self, state, env_steps: int):
    cfg = self.config
    n, sac = int(cfg.train.num_envs), cfg.sac
    tick0 = time.perf_counter()
    keys = [seeds_lib.actor_key(run.seed, self.host["iterations"]) for run in self.runs]
    params = self.params(state)
    steps, metrics, n_updates, act_s, update_s = 0, None, 0, 0.0, 0.0
    for _ in range(int(cfg.train.rollout_len)):
      before = env_steps + steps
      for i, (run, replay) in enumerate(zip(self.runs, self.replays)):
        if before < sac.learning_starts:
          actions = run.random_actions(n)
        else:
          tick = time.perf_counter()
          keys[i], k_act = jax.random.split(keys[i])
          actions = np.asarray(core.act(params[i], run.stacks, k_act))
          act_s += time.perf_counter() - tick
        res, _ = run.env_step(actions)
        replay.add(actions, res.reward, res.terminated, res.truncated, res.obs, res.final_obs, res.crashed)
      steps += n
      owed = (max(0, before + n - sac.learning_starts) // sac.update_every
              - max(0, before - sac.learning_starts) // sac.update_every)
      for _ in range(owed):
        batches = [replay.sample(run.rng, int(sac.batch)) for run, replay in zip(self.runs, self.replays)]
        tick = time.perf_counter()
        state, metrics = jax.block_until_ready(self.steps.update(state, seeds_lib.np_stack(batches)))
        update_s += time.perf_counter() - tick
      if owed:
        params = self.params(state)
      n_updates += owed
      if before + n >= cfg.train.total_steps:
        break
    self.host["iterations"] += 1
    metrics = {} if metrics is None else jax.device_get(metrics)
    out = []
    for i, replay in enumerate(self.replays):
      m = {k: float(v[i]) for k, v in metrics.items()}
      m.update({"time/act_s": act_s, "time/update_s": update_s, "sac/updates": n_updates,
                "replay/size": len(replay), "steps_per_s": steps / (time.perf_counter() - tick0)})
      out.append(m)
    return state, loop.StepOut(steps, out, [run.take_episodes() for run in self.runs])
