#!/usr/bin/env python
"""The paper's Table 6, measured: LFA, ppo_stack and sac_stack on Take Cover and CarRacing, side by side.

  python bin/bench_table6.py                                  # the real configs (slow on CPU: hours)
  python bin/bench_table6.py --smoke                          # tiny sizes, a few minutes: plumbing only
  python bin/bench_table6.py --rows results/bench_table6.json --returns takecover/lfa=runs/ablate/joint
                                                              # re-print saved rows with other returns
  python bin/bench_table6.py --train_steps 20480 --returns \\
      takecover/lfa=runs/ablate/joint,takecover/ppo_stack=runs/ablate/ppo_stack

Every (env, algo) cell runs in a child process of its own, one after another, so
peak host memory (getrusage ru_maxrss) and device memory are that cell's alone.
Per cell:

  params         trained parameters (SAC's target copies are not counted)
  act b=1 / b=N  ms per acting call at batch 1 and batch train.num_envs: the jitted
                 policy on uint8 frames plus the host fetch of its outputs, and for
                 the baselines the host-side frame stacking (median of --repeats)
  train s/100k   EXTRAPOLATED: wall-clock of --train_steps steps of the real training
                 loop (envs included; the first iteration, which compiles, excluded),
                 scaled to 100,000 steps. SAC is timed in its update phase (its first
                 sac.learning_starts steps, random and without updates, cost less). LFA's Stage 1 is measured apart (a short
                 collection and two pre-training epochs, the second timed) and extrapolated to its config
                 (pretrain_steps, pretrain_epochs), then amortised over total_steps.
  peak RSS       the child's peak resident host memory during that short run
  buffers@cap    bytes of the replay at capacity plus the rollout (numpy allocates lazily, so a
                 short run's RSS leaves out the part of the replay it never wrote)
  device peak    peak device bytes in use (GPU only; '-' on CPU)
  return         the last eval/return_mean (and its step) of a finished workdir, if given; of a
                 bin/ablate.py variant folder, mean +- std over its seeds

Ratios against LFA follow the table (the paper claims LFA trains 30 to 43% faster,
uses about half the memory and has the lowest latency; this prints what it finds).
Configs are the presets {env},{algo} (with ',cpu' under --cpu_configs); every size flag overrides them.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from absl import app, flags

from lfa_jax import cli
from lfa_jax.errors import UsageError

ALGOS = ("lfa", "ppo_stack", "sac_stack")
ENVS = ("takecover", "carracing")
SMOKE = {  # tiny sizes: the numbers mean nothing, the plumbing runs in minutes
    "image_size": 32, "channels": "8,16", "latent_dim": 8, "hidden": 32, "num_envs": 2, "rollout_len": 16,
    "ppo_epochs": 1, "minibatch": 16, "train_steps": 96, "replay_capacity": 2048, "sac_batch": 16,
    "learning_starts": 16, "pretrain_steps": 32, "pretrain_epochs": 1, "rep_batch": 16, "policy_batch": 16,
    "rep_every": 16, "repeats": 5, "eval_episodes": 1,
}

_ENVS = flags.DEFINE_string("envs", ",".join(ENVS), "Comma-separated environments.")
_ALGOS = flags.DEFINE_string("algos", ",".join(ALGOS), "Comma-separated algorithms.")
_RETURNS = flags.DEFINE_string("returns", "", "env/algo=workdir,... finished runs (or bin/ablate.py variant "
                               "folders) to read the return from.")
_OUT = flags.DEFINE_string("out", None, "Also write the rows as JSON here.")
_ROWS = flags.DEFINE_string("rows", None, "Measure nothing: print the table of rows saved by --out, with the "
                            "returns re-read from --returns.")
_CHILD = flags.DEFINE_string("child", None, "Internal: measure this env/algo cell inside a child process.")
# What a cell's child process gets from the parent's command line (None / False: not given).
_CELL = {
    "smoke": flags.DEFINE_bool("smoke", False, "Tiny sizes (see SMOKE); explicit flags still override."),
    "cpu_configs": flags.DEFINE_bool("cpu_configs", False, "Use the cpu-budget configs (<env>_cpu)."),
    "train_steps": flags.DEFINE_integer("train_steps", None, "Env steps of the timed run (default 5 rollouts)."),
    "repeats": flags.DEFINE_integer("repeats", None, "Acting calls timed per batch size (default 50)."),
    **{name: flags.DEFINE_integer(name, None, f"Override of the config's {name}.")
       for name in ("image_size", "latent_dim", "hidden", "num_envs", "rollout_len", "ppo_epochs", "minibatch",
                    "replay_capacity", "sac_batch", "learning_starts", "pretrain_steps", "pretrain_epochs",
                    "rep_batch", "policy_batch", "rep_every", "eval_episodes", "env_workers")},
    "channels": flags.DEFINE_string("channels", None, "Comma-separated conv filters, e.g. 32,64,128,256."),
    "conv_impl": flags.DEFINE_string("conv_impl", None, "Override of net.conv_impl."),
    "compute_dtype": flags.DEFINE_string("compute_dtype", None, "Override of net.compute_dtype."),
}


def _cell_args() -> dict:
  """The cell flags given: name -> value."""
  return {k: h.value for k, h in _CELL.items() if h.value is not None and h.value is not False}


def _sizes(args: dict) -> dict:
  sizes = dict(SMOKE) if args.get("smoke") else {}
  for k, v in args.items():
    if k in SMOKE | {"conv_impl": 0, "compute_dtype": 0, "env_workers": 0}:
      sizes[k] = v
  return sizes


def _config(env: str, algo: str, sizes: dict, cpu: bool):
  from lfa_jax.presets import get_config
  c = get_config(",".join([env, algo] + (["cpu"] if cpu else [])))
  t, net = c.train, c.net
  for key, group, field in (("image_size", c.env, "image_size"), ("latent_dim", net, "latent_dim"),
                            ("hidden", net, "hidden"), ("conv_impl", net, "conv_impl"),
                            ("compute_dtype", net, "compute_dtype"), ("num_envs", t, "num_envs"),
                            ("rollout_len", t, "rollout_len"), ("ppo_epochs", t, "ppo_epochs"),
                            ("minibatch", t, "minibatch"), ("replay_capacity", t, "replay_capacity"),
                            ("rep_batch", t, "rep_batch"), ("policy_batch", t, "policy_batch"),
                            ("rep_every", t, "rep_every"), ("env_workers", t, "env_workers"),
                            ("sac_batch", c.sac, "batch"), ("learning_starts", c.sac, "learning_starts")):
    if key in sizes:
      group[field] = sizes[key]
  if "channels" in sizes:
    net.channels = tuple(int(x) for x in str(sizes["channels"]).split(","))
  c.log.tensorboard = False
  c.log.save_replay = False
  return c


# ----------------------------------------------------------------------------- child: one cell


def _act_timer(config, algo: str):
  """(call(batch) -> seconds per call, params, param counts, replay bytes at capacity)."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from lfa_jax import envs as envs_lib
  from lfa_jax.agents import learner as learner_lib
  from lfa_jax.nets import networks as nets
  from lfa_jax.agents import lfa
  from lfa_jax.agents import stack
  from lfa_jax.data import framestack

  env = envs_lib.make_env_fn(config)(0)
  space, frame_shape = env.action_space, tuple(env.observation_space.shape)
  env.close()
  spec = nets.ActionSpec.from_space(space)
  cap = int(config.train.replay_capacity)
  frame_bytes = int(np.prod(frame_shape))
  rollout, k = int(config.train.num_envs) * int(config.train.rollout_len), int(config.env.frame_stack)
  key = jax.random.PRNGKey(0)
  if algo == "lfa":
    state = lfa.build(config, space)
    params = state.params
    counts = nets.param_counts(params)
    act = learner_lib.make_act_fn(False)
    # LFA's replay stores one uint8 frame per transition; its rollout holds T x N frames.
    replay_bytes = (cap + rollout) * frame_bytes

    def call(n, obs):
      prev_mu = jnp.zeros((n, params.spec.latent_dim), jnp.float32)
      prev_a = jnp.zeros((n,) if spec.discrete else (n, spec.size), jnp.int32 if spec.discrete else jnp.float32)
      out = act(params, obs, prev_mu, prev_a, np.zeros(n, bool), jnp.float32(0.1), key)
      return np.asarray(out.action)
  else:
    from lfa_jax.agents import ppo_stack, sac_stack
    mod = ppo_stack if algo == "ppo_stack" else sac_stack
    state = mod.build(config, stack.stack_obs_shape(config), space)
    params = state.params
    counts = mod.param_counts(params)
    # sac_stack: single frames in the replay; ppo_stack: its rollout of T x N stacks.
    replay_bytes = cap * frame_bytes if algo == "sac_stack" else rollout * k * frame_bytes
    stackers = {}

    def call(n, obs):
      if n not in stackers:
        stackers[n] = framestack.FrameStacker(n, frame_shape, int(config.env.frame_stack))
        stackers[n].reset(obs)
      stacks = stackers[n].step(obs, np.zeros(n, bool))
      out = ppo_stack.act(params, stacks, jnp.float32(0.1), key).action if algo == "ppo_stack" else \
          sac_stack.act(params, stacks, key)
      return np.asarray(out)
  rng = np.random.default_rng(0)

  def timed(n: int, repeats: int) -> float:
    obs = rng.integers(0, 256, (n, *frame_shape)).astype(np.uint8)
    for _ in range(3):
      call(n, obs)
    times = []
    for _ in range(repeats):
      tick = time.perf_counter()
      call(n, obs)
      times.append(time.perf_counter() - tick)
    return float(np.median(times))
  return timed, counts, replay_bytes


def _train_rate(config, algo: str, train_steps: int, sizes: dict) -> dict:
  """Seconds per 100k steps of a short real run (EXTRAPOLATED), from its metrics.jsonl."""
  from lfa_jax import agents
  from lfa_jax.run import layout, loop
  t = config.train
  rollout = int(t.num_envs) * int(t.rollout_len)
  full_pretrain_steps, full_epochs, full_total = int(t.pretrain_steps), int(t.pretrain_epochs), int(t.total_steps)
  config.eval.every = 10 ** 9  # no evaluation inside the timed run (one at its end, not timed)
  config.eval.episodes = int(sizes.get("eval_episodes", 1))
  config.log.checkpoint_every = 10 ** 9
  out = {}
  with tempfile.TemporaryDirectory(prefix="bench_table6_") as wd:
    if algo == "lfa":
      bench_pretrain = int(sizes.get("pretrain_steps", rollout))
      config.train.pretrain_steps = bench_pretrain
      config.train.pretrain_epochs = 2  # the first epoch compiles; the second is timed
      config.train.total_steps = bench_pretrain + train_steps
      tick = time.perf_counter()
      loop.train(agents.make_agent, config, wd, progress=False)
      out["run_s"] = time.perf_counter() - tick
      recs = layout.read_metrics(wd)
      joint = [r for r in recs if "ppo/loss" in r and "steps_per_s" in r]
      epoch_s = [r["pretrain/epoch_s"] for r in recs if "pretrain/epoch_s" in r]
      if epoch_s:
        # The last epoch over bench_pretrain steps, scaled to full_pretrain_steps, times full_epochs.
        stage1_s = epoch_s[-1] * full_pretrain_steps / max(bench_pretrain, 1) * full_epochs
        out["stage1_s_full"] = stage1_s
        out["stage1_s_per_100k"] = stage1_s * 100_000 / max(full_total, 1)
    else:
      if algo == "sac_stack":
        config.sac.learning_starts = int(sizes.get("learning_starts", min(int(config.sac.learning_starts), rollout)))
      config.train.total_steps = train_steps
      tick = time.perf_counter()
      loop.train(agents.make_agent, config, wd, progress=False)
      out["run_s"] = time.perf_counter() - tick
      recs = layout.read_metrics(wd)
      joint = [r for r in recs if "steps_per_s" in r]
      if algo == "sac_stack":
        joint = [r for r in joint if r.get("sac/updates", 0) > 0]
    if len(joint) >= 2:
      first, last = joint[0], joint[-1]  # the first measured iteration compiles: start the clock after it
      out["train_s_per_100k"] = (last["wall_s"] - first["wall_s"]) / max(last["step"] - first["step"], 1) * 100_000
      out["timed_steps"] = last["step"] - first["step"]
    else:
      out["train_s_per_100k"] = float("nan")
      out["timed_steps"] = 0
      out["note"] = "fewer than 2 timed iterations: raise --train_steps"
    if "stage1_s_per_100k" in out:
      out["train_s_per_100k_with_stage1"] = out["train_s_per_100k"] + out["stage1_s_per_100k"]
  return out


def _child(cell: str, args: dict) -> None:
  import jax

  from lfa_jax import hardware
  env, algo = cell.split("/")
  sizes = _sizes(args)
  config = _config(env, algo, sizes, bool(args.get("cpu_configs")))
  repeats = int(sizes.get("repeats", 50))
  timed, counts, replay_bytes = _act_timer(config, algo)
  n = int(config.train.num_envs)
  row = {"env": env, "algo": algo, "params": counts["total"], "param_counts": counts,
         "act_ms_b1": 1e3 * timed(1, repeats), "act_ms_bN": 1e3 * timed(n, repeats), "num_envs": n,
         "replay_bytes_at_capacity": replay_bytes, "backend": jax.default_backend(), "machine": hardware.describe()}
  if algo == "sac_stack" and "rollout_len" not in sizes:
    # An iteration only sets SAC's logging granularity: make it ~64 updates, not num_envs x 256 of them.
    config.train.rollout_len = max(1, 64 * int(config.sac.update_every) // n)
  rollout = n * int(config.train.rollout_len)
  default_steps = 5 * rollout if algo != "sac_stack" else min(int(config.sac.learning_starts), rollout) + 6 * rollout
  train_steps = int(sizes.get("train_steps", default_steps))
  row.update(_train_rate(config, algo, train_steps, sizes))
  row["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
  stats = jax.devices()[0].memory_stats() if jax.default_backend() == "gpu" else None
  row["device_peak_bytes"] = (stats or {}).get("peak_bytes_in_use")
  print("ROW " + json.dumps(row), flush=True)


# ----------------------------------------------------------------------------- parent: the table


def _read_return(workdir: str):
  """(mean, step, std, n) of the last eval/return_mean over the seeds of a workdir (std with ddof=1,
  step the smallest)."""
  import numpy as np
  from lfa_jax.run import layout
  last = []
  for seed in layout.read_seeds(workdir):
    evals = [r for r in layout.read_metrics(workdir, seed) if "eval/return_mean" in r]
    if evals:
      last.append((evals[-1]["eval/return_mean"], evals[-1]["step"]))
  if not last:
    return None
  values = np.array([v for v, _ in last])
  return (float(values.mean()), min(st for _, st in last), float(values.std(ddof=1)) if len(last) > 1 else None,
          len(last))


def _mb(x):
  return "-" if x is None else f"{x / 2 ** 20:,.0f}"


def _fmt(x, spec=".1f"):
  return "-" if x is None or x != x else format(x, spec)


def _fmt_return(ret) -> str:
  if not ret:
    return "-"
  if len(ret) > 2 and ret[2] is not None:
    return f"{ret[0]:.1f} +- {ret[2]:.1f} (n={ret[3]}, {ret[1]:,})"
  return f"{ret[0]:.1f} ({ret[1]:,})"


def _table(rows: list[dict]) -> str:
  head = ("env", "algo", "params", "act ms b=1", "act ms b=N", "train s/100k*", "(+Stage 1)", "peak RSS MB",
          "buffers@cap MB", "device peak MB", "return (step)")
  lines = [head]
  for r in rows:
    ret = r.get("return")
    lines.append((r["env"], r["algo"], f"{r['params']:,}", _fmt(r["act_ms_b1"], ".2f"),
                  f"{_fmt(r['act_ms_bN'], '.2f')} (N={r['num_envs']})", _fmt(r.get("train_s_per_100k"), ",.0f"),
                  _fmt(r.get("train_s_per_100k_with_stage1"), ",.0f"), _mb(r.get("peak_rss_bytes")),
                  _mb(r.get("replay_bytes_at_capacity")), _mb(r.get("device_peak_bytes")),
                  _fmt_return(ret)))
  widths = [max(len(str(l[i])) for l in lines) for i in range(len(head))]
  out = ["  ".join(str(c).ljust(w) for c, w in zip(l, widths)) for l in lines]
  out.insert(1, "  ".join("-" * w for w in widths))
  return "\n".join(out)


def _ratios(rows: list[dict]) -> str:
  keys = (("params", "params"), ("act_ms_b1", "act b=1"), ("act_ms_bN", "act b=N"),
          ("train_s_per_100k", "train time"), ("peak_rss_bytes", "peak RSS"),
          ("replay_bytes_at_capacity", "buffers@cap"), ("device_peak_bytes", "device peak"))
  lines = ["Ratios baseline / LFA (above 1: LFA uses less; train time uses LFA's Stage 2 rate, "
           "and with its amortised Stage 1 in brackets):"]
  for env in dict.fromkeys(r["env"] for r in rows):
    lfa = next((r for r in rows if r["env"] == env and r["algo"] == "lfa"), None)
    if lfa is None:
      continue
    for r in rows:
      if r["env"] != env or r["algo"] == "lfa":
        continue
      parts = []
      for k, label in keys:
        a, b = r.get(k), lfa.get(k)
        if a is None or b in (None, 0) or a != a or b != b:
          continue
        text = f"{label} {a / b:.2f}x"
        if k == "train_s_per_100k" and lfa.get("train_s_per_100k_with_stage1"):
          text += f" ({a / lfa['train_s_per_100k_with_stage1']:.2f}x)"
        parts.append(text)
      ra, rb = r.get("return"), lfa.get("return")
      if ra and rb:
        parts.append(f"return {ra[0]:.1f} vs LFA {rb[0]:.1f}")
      lines.append(f"  {env} {r['algo']}: " + ", ".join(parts))
  return "\n".join(lines)


def table(envs: str, algos: str, cell_args: dict, returns: str, saved_rows, out) -> int:
  """Measures every env/algo cell in a child process of its own (or reads `saved_rows`) and prints Table 6."""
  returns_of = {}
  for item in filter(None, returns.split(",")):
    cell, path = item.split("=", 1)
    returns_of[cell] = path
  forwarded = []
  for k, v in cell_args.items():
    forwarded += [f"--{k}"] if v is True else [f"--{k}", str(v)]
  rows = []
  if saved_rows:
    rows = json.loads(Path(saved_rows).read_text())
    for row in rows:
      path = returns_of.get(f"{row['env']}/{row['algo']}")
      if path:
        row["return"] = _read_return(path) if Path(path).exists() else None
  for env in envs.split(",") if not saved_rows else ():
    for algo in algos.split(","):
      if algo not in ALGOS or env not in ENVS:
        raise UsageError(f"unknown cell {env}/{algo}; envs {ENVS}, algos {ALGOS}")
      cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{env}/{algo}", *forwarded]
      tick = time.perf_counter()
      proc = subprocess.run(cmd, capture_output=True, text=True)
      row_lines = [l for l in proc.stdout.splitlines() if l.startswith("ROW ")]
      if proc.returncode or not row_lines:
        print(f"{env}/{algo}: child failed (rc {proc.returncode})\n{proc.stderr[-3000:]}", file=sys.stderr)
        continue
      row = json.loads(row_lines[-1][4:])
      path = returns_of.get(f"{env}/{algo}")
      row["return"] = _read_return(path) if path and Path(path).exists() else None
      rows.append(row)
      print(f"[{env}/{algo} measured in {time.perf_counter() - tick:.0f} s]", file=sys.stderr, flush=True)
  if not rows:
    return 1
  backend = rows[0]["backend"]
  print(f"measured on: {rows[0].get('machine', '(machine not recorded)')}")
  print(f"Table 6 ({'SMOKE SIZES: numbers are meaningless' if cell_args.get('smoke') else 'configured sizes'}; backend {backend}; "
        f"load average {os.getloadavg()[0]:.2f})")
  print(_table(rows))
  print("* train s/100k is EXTRAPOLATED from a short run "
        f"({', '.join(str(r.get('timed_steps', 0)) for r in rows)} timed steps per cell), envs included; "
        "'(+Stage 1)' adds LFA's pre-training, extrapolated from one short epoch (after a compiling one) and amortised over total_steps.")
  print(_ratios(rows))
  if out:
    Path(out).write_text(json.dumps(rows, indent=2))
  return 0


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _CHILD.value:
    _child(_CHILD.value, _cell_args())
    return 0
  return table(_ENVS.value, _ALGOS.value, _cell_args(), _RETURNS.value, _ROWS.value, _OUT.value)


if __name__ == "__main__":
  cli.run(main)
