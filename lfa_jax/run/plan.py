"""Run-length planner: measures a config's learner and actor calls here, then sums them over its schedule.

`measure(agents, config)` times, on this machine and at the config's sizes: one `pretrain_step`
(train.pretrain_batch pairs, by default rep_batch), one `representation_update` (rep_batch
pairs + train.policy_batch rollout samples), one `ppo_update` on a num_envs x rollout_len rollout, one acting call at
num_envs (and at eval.episodes), and, with the config's envs, a random-policy chunk and a
policy rollout through the real `Actor`. `estimate(agents, config, timings)` turns them into the
expected wall-clock of the training loop's schedule:

  Stage 1  collection: pretrain_steps random steps;
           pre-training: pretrain_epochs x (pairs // pretrain_batch) pretrain steps.
  Stage 2  rollouts: ceil((total_steps - pretrain_steps) / rollout size), each collected
           (env steps and acting, as the Actor overlaps them) then one ppo_update;
           representation updates: one every rep_every env steps (none for fixedrep);
           evaluations: eval.episodes episodes every eval.every steps, at an assumed length.

For `ppo_stack` (PPO on frame stacks, no Stage 1 and no representation updates) it times one
PPO update of the stack encoder and heads on a rollout of u8 frame stacks and the acting call
on stacks; a rollout is then its random-policy env steps plus one acting call per step, as the
ppo_stack agent collects them. `sac_stack` is not covered.

Not included: XLA compiles (tens of seconds once per run), checkpoints, process start-up.
Timings are medians after a warm-up call; on a shared machine they are noisy.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import numpy as np

from lfa_jax import config as config_lib
from lfa_jax import envs as envs_lib
from lfa_jax.errors import UsageError
from lfa_jax.nets import networks as nets


@dataclasses.dataclass
class Timings:
  """Measured costs, in milliseconds (ms) or seconds (s) per call."""
  pretrain_ms: float
  rep_ms: float
  ppo_ms: float
  act_ms: float  # one acting call at train.num_envs
  act_eval_ms: float  # one deterministic acting call at eval.episodes
  random_chunk_s: Optional[float] = None  # num_envs x rollout_len random-policy steps through the Actor
  rollout_s: Optional[float] = None  # one policy rollout (env steps + acting) through the Actor
  env_step_ms: Optional[float] = None  # one env.step inside the simulator, per env
  random_episode_len: Optional[float] = None  # mean agent steps of a random-policy episode
  env_note: str = ""  # why the env timings are missing, when they are
  machine: str = ""
  compute_dtype: str = ""


def median_s(fn, repeats: int) -> float:
  fn()  # compile + warm up
  times = []
  for _ in range(max(1, repeats)):
    tick = time.perf_counter()
    fn()
    times.append(time.perf_counter() - tick)
  return float(np.median(times))


def actions(rng, spec: nets.ActionSpec, shape) -> np.ndarray:
  if spec.discrete:
    return rng.integers(0, spec.size, shape).astype(np.int32)
  return rng.uniform(-1, 1, (*shape, spec.size)).astype(np.float32)


def obs_and_action(config) -> tuple:
  info = envs_lib.env_info(config.env_name, **envs_lib.env_options(config))
  if info.discrete:
    return info.obs_shape, nets.ActionSpec("discrete", info.action_dim)
  return info.obs_shape, nets.ActionSpec("continuous", info.action_dim, (-1.0,) * info.action_dim,
                                         (1.0,) * info.action_dim)


def measure(agents, config, repeats: int = 2, envs: bool = True, log=print) -> Timings:
  """Times the config's calls on this machine (see the module docstring); `log` gets progress lines.

  `agents`: the `lfa_jax.agents` package; the algorithm's module times its own calls
  (`plan_timings`, which LFA and ppo_stack have).
  """
  algo = config.algo
  kind = agents.module(algo)
  if not hasattr(kind, "plan_timings"):
    raise UsageError(f"the planner plans LFA and ppo_stack runs; config.algo is {algo!r}")
  return kind.plan_timings(config, repeats, envs, log)


def with_envs(timings: Timings, envs: bool, log, measure_envs) -> Timings:
  """`timings` after `measure_envs()` (which fills its env fields and returns a log line), unless `envs` is False.

  A missing simulator is noted in `timings.env_note` and the plan goes on without env stepping.
  """
  if not envs:
    timings.env_note = "envs not measured (--no_envs)"
    return timings
  try:
    log(measure_envs())
  except Exception as e:  # no simulator here: plan without env stepping, and say so
    timings.env_note = f"envs not measured ({type(e).__name__}: {e})"
    log(f"  {timings.env_note}")
  return timings


def _eval_points(config) -> int:
  """Evaluations the training loop runs: each rollout that crosses a multiple of eval.every, and the last."""
  t, every = config.train, int(config.eval.every)
  size = int(t.num_envs * t.rollout_len)
  step, last, count = int(t.pretrain_steps), int(t.pretrain_steps), 0
  while step < t.total_steps:
    step += size
    if step // every > last // every or step >= t.total_steps:
      count += 1
      last = step
  return count


def estimate(agents, config, timings: Timings, eval_len: Optional[float] = None) -> dict:
  """Expected seconds of each part of the schedule (see the module docstring); pure arithmetic.

  `agents`: the `lfa_jax.agents` package; the algorithm's module counts its RL updates (`rl_updates`).
  """
  t = config.train
  size = int(t.num_envs * t.rollout_len)
  batch = config_lib.pretrain_batch(config)
  batches = config_lib.pretrain_pairs(config) // batch
  out = {"pretrain_batch": batch, "pretrain_batches_per_epoch": batches}
  if timings.random_chunk_s is not None:
    out["collect_s"] = t.pretrain_steps / size * timings.random_chunk_s
  else:
    out["collect_s"] = 0.0
  out["pretrain_s"] = t.pretrain_epochs * batches * timings.pretrain_ms / 1000
  out["stage1_s"] = out["collect_s"] + out["pretrain_s"]
  steps2 = max(0, int(t.total_steps) - int(t.pretrain_steps))
  rollouts = agents.module(config.algo).rl_updates(config)
  end = int(t.pretrain_steps) + rollouts * size
  lfa = config.algo == "lfa"
  n_rep = 0 if config.variant == "fixedrep" or not lfa else end // t.rep_every - t.pretrain_steps // t.rep_every
  out.update(rollouts=rollouts, rep_updates=n_rep, stage2_steps=steps2)
  out["act_s"] = rollouts * t.rollout_len * timings.act_ms / 1000
  out["rollout_s"] = rollouts * timings.rollout_s if timings.rollout_s is not None else out["act_s"]
  out["env_s"] = max(0.0, out["rollout_s"] - out["act_s"]) if timings.rollout_s is not None else 0.0
  out["ppo_s"] = rollouts * timings.ppo_ms / 1000
  out["rep_s"] = n_rep * timings.rep_ms / 1000
  evals = _eval_points(config)
  length = eval_len if eval_len is not None else (timings.random_episode_len or 0.0)
  per_step_ms = timings.act_eval_ms + config.eval.episodes * (timings.env_step_ms or 0.0)
  out.update(evals=evals, eval_len=length, eval_s=evals * length * per_step_ms / 1000)
  out["stage2_s"] = out["rollout_s"] + out["ppo_s"] + out["rep_s"] + out["eval_s"]
  out["stage2_steps_per_s"] = steps2 / out["stage2_s"] if out["stage2_s"] else float("nan")
  out["total_s"] = out["stage1_s"] + out["stage2_s"]
  return out


def _parse_value(text: str):
  """A Python literal (100, 0.1, True, (0, 1)), 'true' / 'false' as bools, else the text itself."""
  import ast
  if text.lower() in ("true", "false"):
    return text.lower() == "true"
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def apply_overrides(config, items):
  """`config` with each 'group.key=value' of `items` set (values parsed as Python literals), validated."""
  for item in items:
    key, sep, value = item.partition("=")
    if not sep:
      raise UsageError(f"--set takes key=value (e.g. train.rep_every=100), got {item!r}")
    node = config
    *groups, leaf = key.split(".")
    for name in (*groups, leaf):  # a key the config lacks: the one-line error of --config.<key> (lfa_jax.cli)
      if not hasattr(node, "keys") or name not in node.keys():
        from lfa_jax import cli
        from lfa_jax.errors import ConfigKeyError
        raise ConfigKeyError(cli.override_message(KeyError(name), ["", f"--config.{key}={value}"]))
      if name != leaf:
        node = node[name]
    node[leaf] = _parse_value(value)
  return config_lib.validate(config)


def _hms(seconds: float) -> str:
  s = int(round(seconds))
  return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def report(config, timings: Timings, est: dict) -> str:
  """The plan as printed by bin/plan.py."""
  t = config.train
  size = t.num_envs * t.rollout_len
  row = lambda name, s, note="": f"  {name:34s} {s:10.1f} s  {_hms(s):>10s}  {note}"
  algo = config.algo
  what = f"variant {config.variant}" if algo == "lfa" else f"baseline {algo}"
  lines = [
      f"net.compute_dtype {config.net.compute_dtype} -> {timings.compute_dtype}, conv_impl {config.net.conv_impl}, "
      f"{what}",
      "",
  ]
  if algo == "lfa":
    lines += [
        f"Stage 1 ({t.pretrain_steps:,} random steps, {t.pretrain_epochs} epochs x "
        f"{est['pretrain_batches_per_epoch']} batches of {est['pretrain_batch']})",
        row("collection", est["collect_s"], "" if timings.random_chunk_s is not None else timings.env_note),
        row("pre-training", est["pretrain_s"], f"{timings.pretrain_ms:.0f} ms a step"),
        row("Stage 1 total", est["stage1_s"]),
        "",
    ]
  else:
    lines += [f"Stage 1: none ({algo} trains on frame stacks from the first step)", ""]
  lines += [
      f"Stage 2 ({est['stage2_steps']:,} steps: {est['rollouts']} rollouts of {size}, "
      f"{est['rep_updates']} representation updates at rep_every {t.rep_every})",
      row("rollouts (env + acting)", est["rollout_s"],
          f"acting {est['act_s']:.0f} s at {timings.act_ms:.1f} ms a call" +
          (f", env {est['env_s']:.0f} s" if timings.rollout_s is not None else f"; {timings.env_note}")),
      row("ppo_update", est["ppo_s"], f"{timings.ppo_ms:.0f} ms a rollout"),
      row("representation updates", est["rep_s"], f"{timings.rep_ms:.0f} ms each (policy batch {t.policy_batch})"),
      row("evaluations", est["eval_s"], f"{est['evals']} x {config.eval.episodes} episodes at ~{est['eval_len']:.0f} "
          f"steps (random-policy length unless --eval_len)" if est["eval_len"] else
          f"{est['evals']} evaluations not estimated (no episode length: measure the envs or pass --eval_len)"),
      row("Stage 2 total", est["stage2_s"], f"{est['stage2_steps_per_s']:.1f} env steps/s"),
      "",
      row("run total", est["total_s"], "(compiles, checkpoints and start-up not included)"),
  ]
  return "\n".join(lines)
