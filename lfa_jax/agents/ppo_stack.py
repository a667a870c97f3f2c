"""`ppo_stack` in the training loop: a rollout of num_envs x rollout_len steps per seed, then one PPO update.

The networks, loss and update are `lfa_jax.baselines.ppo_stack`'s: LFA's CNN on k
stacked frames, trained end to end by the PPO loss; continuous actions get LFA's
exploration noise, and logp is the density under the behaviour distribution.
"""

from __future__ import annotations

import time
from typing import Sequence

import jax
import numpy as np

from lfa_jax import learner as learner_lib
from lfa_jax import rl
from lfa_jax.agents import stack
from lfa_jax.baselines import ppo_stack as core
from lfa_jax.run import loop
from lfa_jax.run import seeds as seeds_lib

ALGO = core.ALGO
STAGE = "train"


def build_state(config):
  """A fresh single-seed train state of `config` (for restoring a checkpoint)."""
  from lfa_jax.baselines import common
  return core.build(config, common.stack_obs_shape(config), common.action_space_of(config))


class Agent:
  """ppo_stack over `seeds` in lockstep (the `lfa_jax.run.loop.Agent` interface)."""

  algo = ALGO

  def __init__(self, config, seeds: Sequence[int], seed_exec: str):
    if config.algo != ALGO:
      raise ValueError(f"the {ALGO} agent trains algo {ALGO!r}, the config says {config.algo!r}")
    self.config = config
    self.configs = [seeds_lib.seed_config(config, s) for s in seeds]
    self.n = len(self.configs)
    cfg = rl.freeze_config(config)
    self.steps = seeds_lib.SeedSteps(self.n, seed_exec, update=lambda s, r: core.update_step(s, r, cfg))
    self.runs = stack.make_seeds(self.configs)
    self.host = {"iterations": 0}

  def init_state(self):
    run = self.runs[0]
    state = seeds_lib.stack([core.build(c, run.obs_shape, run.vec.single_action_space) for c in self.configs])
    for r in self.runs:
      r.reset()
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

  def replay_state(self):
    return None

  def load_replay_state(self, replays) -> None:
    pass

  def close(self) -> None:
    for run in self.runs:
      run.close()

  def _noise(self, env_steps: int) -> jax.Array:
    t = self.config.train
    return learner_lib.noise_scale(env_steps, t.total_steps, t.noise_start, t.noise_end)

  def _collect(self, run: stack.StackSeed, params, noise, key) -> core.StackRollout:
    cfg = self.config
    t_len, n = int(cfg.train.rollout_len), int(cfg.train.num_envs)
    gamma, scale = float(cfg.loss.gamma), float(cfg.loss.reward_scale)
    spec = run.action_spec
    obs = np.zeros((t_len, n, *run.obs_shape), np.uint8)
    actions = np.zeros((t_len, n) if spec.discrete else (t_len, n, spec.size), np.int32 if spec.discrete else np.float32)
    logp, values, rewards, discounts = (np.zeros((t_len, n), np.float32) for _ in range(4))
    mask = np.ones((t_len, n), np.float32)
    for t in range(t_len):
      key, k_act = jax.random.split(key)
      out = core.act(params, run.stacks, noise, k_act)
      a = np.asarray(out.action)
      obs[t], actions[t], logp[t], values[t] = run.stacks, a, np.asarray(out.logp), np.asarray(out.value)
      res, final = run.env_step(a)
      cut = res.truncated & ~res.terminated
      r = res.reward * scale
      if cut.any():  # bootstrap a truncation from the value of its true final stack
        r = r + gamma * np.asarray(core.act(params, final, noise, k_act).value) * cut
      # A crash loses the step's transition: advantage 0 (the step before bootstraps from this
      # stack's value) and out of the loss. A truncation here would add (gamma - 1) V.
      r = np.where(res.crashed, values[t], r)
      mask[t] = ~res.crashed
      rewards[t] = r
      discounts[t] = gamma * (1.0 - (res.terminated | res.truncated | res.crashed))
    key, k_last = jax.random.split(key)
    last_value = np.asarray(core.act(params, run.stacks, noise, k_last).value)
    noise_std = np.full((t_len, n), 0.0 if spec.discrete else noise, np.float32)
    return core.StackRollout(obs, actions, logp, values, rewards, discounts, last_value, noise_std, mask)

  def _iteration(self, state, env_steps: int):
    tick = time.perf_counter()
    noise = self._noise(env_steps)
    rollouts = [self._collect(run, p, noise, seeds_lib.actor_key(run.seed, self.host["iterations"]))
                for run, p in zip(self.runs, self.params(state))]
    collect_s = time.perf_counter() - tick
    tick = time.perf_counter()
    state, metrics = jax.block_until_ready(self.steps.update(state, seeds_lib.np_stack(rollouts)))
    update_s = time.perf_counter() - tick
    metrics = jax.device_get(metrics)
    steps = int(np.prod(rollouts[0].rewards.shape))
    self.host["iterations"] += 1
    out = []
    for i in range(self.n):
      m = {k: float(v[i]) for k, v in metrics.items()}
      m.update({"time/collect_s": collect_s, "time/ppo_s": update_s, "noise_scale": float(noise),
                "steps_per_s": steps / (time.perf_counter() - tick + collect_s)})
      out.append(m)
    return state, loop.StepOut(steps, out, [run.take_episodes() for run in self.runs])
