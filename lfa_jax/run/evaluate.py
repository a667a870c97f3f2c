"""Evaluating a saved agent end to end, as bin/evaluate.py does: which agent, which seeds, what is printed and written.

`evaluate_workdir` needs only a workdir: its config.json and checkpoints/ (or params/, the
exported params without optimiser state; see `lfa_jax.run.export`), and for a workdir of
several seeds the position of one seed (`seed_index`). Seeds default to the run's
'dev' set (`seed_set`), on which tuning decisions are made; 'report' (fresh seeds, for the
final figure of a frozen preset only) must be asked for, and 'select' holds the seeds on which
the in-training evaluations chose the best checkpoint (docs/protocol.md). None overlaps the
training seeds or another set; the printed line and the JSON (seed_set, seed_set_version,
seeds) say which set was used. Every algorithm evaluates through `evaluate_seed`, which
asks the algorithm's module (`agents.module(algo)`, the `lfa_jax.agents` package passed in)
what it can evaluate and to run the episodes: LFA a greedy or sampled policy and a video,
the frame-stack baselines (ppo_stack, sac_stack) their greedy policy, no video.

`evaluate_all_seeds` (bin/evaluate.py --all_seeds) evaluates every seed of a workdir with its
final params (the latest checkpoint, not the best), each on its own episode seeds, and writes
one file per policy, episode count and set, `<workdir>/final_eval/<policy>_<episodes>_<set>.json`
(`final_eval_path`), which `lfa_jax.analysis.report` (bin/report.py --returns
final_eval:<policy>_<episodes>_<set>) reads. Files named `<policy>_<episodes>.json` were written
before the 'dev' set existed and hold 'dev' episodes; they stay readable under that name.

The episode loop itself is `lfa_jax.run.evaluation`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lfa_jax import envs as envs_lib
from lfa_jax.errors import MissingPathError, UsageError
from lfa_jax.nets import networks as nets
from lfa_jax.run import checkpoint as ckpt_lib
from lfa_jax.run import evaluation
from lfa_jax.run import export
from lfa_jax.run import layout

SEED_SETS = evaluation.SEED_SETS
# What bin/evaluate.py evaluates on unless told otherwise: the tuning episodes, never the fresh 'report' ones.
DEFAULT_SEED_SET = "dev"
POLICIES = (*export.POLICIES, "random")
_FINAL_EVAL_NAME = re.compile(r"(?P<policy>[a-z]+)_(?P<episodes>[0-9]+)(?:_(?P<seed_set>[a-z]+))?")


def check_request(episodes: int, max_steps: int, seeds: Optional[Sequence[int]]) -> None:
  """Raises ValueError for counts below 1 or an empty explicit seed list."""
  if episodes < 1:
    raise UsageError(f"--episodes must be >= 1, got {episodes}")
  if max_steps < 1:
    raise UsageError(f"--max_steps must be >= 1, got {max_steps}")
  if seeds is not None and not seeds:
    raise UsageError("--seeds is empty: give comma-separated integers (--seeds 1,2,3), or drop it to evaluate "
                     "--episodes episodes on the config's evaluation seeds")


def seed_text(summary: dict) -> str:
  """'dev seeds 1500003..1500102, ...' and the like, for the printed summary."""
  seeds = summary["seeds"]
  span = f"{seeds[0]}..{seeds[-1]}" if seeds == list(range(seeds[0], seeds[0] + len(seeds))) else ",".join(map(str, seeds))
  note = {"dev": ", the tuning episodes, disjoint from the checkpoint-selection seeds",
          "report": ", fresh episodes for a frozen preset's final figure",
          "select": ", the checkpoint-selection seeds"}.get(summary["seed_set"], "")
  return f"{summary['seed_set']} seeds {span}{note}"


def load_agent(agents, workdir, step: Optional[int] = None, seed_index: Optional[int] = None) -> export.LoadedPolicy:
  """The policy of a workdir (any algorithm), or of seed `seed_index` of a multi-seed one (which needs it).

  `workdir`: a `layout.Workdir` (or its path). `agents`: the `lfa_jax.agents` package, passed in by the entry point.
  """
  wd = layout.Workdir.of(workdir)
  return export.load_agent(agents, wd, step=step, seed_index=wd.only_index(seed_index), algo=wd.algo)


def evaluate_seed(agents, workdir, seeds: Optional[Sequence[int]] = None, episodes: int = 10,
                  step: Optional[int] = None, max_steps: int = 100_000, seed_set: str = DEFAULT_SEED_SET,
                  seed_index: Optional[int] = None, policy: str = "greedy", video: Optional[str] = None) -> dict:
  """Returns of one seed's saved params (checkpoint `step`: default the best by eval return, else the latest).

  Any algorithm: its module (`agents.module(algo)`) says what it can evaluate (LFA: 'greedy' or
  'sample', a video; a baseline: 'greedy', no video) and runs the episodes. Without `seeds`,
  `episodes` seeds of `seed_set` (one of `SEED_SETS`); the summary's seed_set is 'explicit'
  when `seeds` are given. `workdir`: a `layout.Workdir` (or its path). Prints nothing.
  """
  wd = layout.Workdir.of(workdir)
  agents.module(wd.algo).check_evaluation(policy, video)  # before loading: the argument is wrong
  agent = load_agent(agents, wd, step, seed_index)
  if seeds is None:
    seeds = agent.eval_seeds(episodes, seed_set)
  else:
    seed_set = "explicit"
  return agent.evaluate(seeds, max_steps=max_steps, video=video, seed_set=seed_set, policy=policy)


def check_arguments(episodes: int, max_steps: int, seeds: Optional[Sequence[int]], seed_set: str, all_seeds: bool,
                    step: Optional[int], seed_index: Optional[int], video: Optional[str]) -> None:
  """Raises UsageError for a request of `evaluate_workdir` that no workdir can satisfy (checked before one is opened)."""
  check_request(episodes, max_steps, seeds)
  if seed_set not in SEED_SETS:
    raise UsageError(f"--seed_set must be one of {SEED_SETS}, got {seed_set!r}")
  if all_seeds:
    given = {"--step": step, "--seed_index": seed_index, "--video": video, "--seeds": seeds}
    clash = [name for name, value in given.items() if value is not None]
    if clash:
      raise UsageError(f"--all_seeds cannot be combined with {', '.join(clash)}: it evaluates every seed of the "
                       f"workdir with its final params (the latest checkpoint), each on its own --episodes episode "
                       f"seeds of --seed_set, and writes no video. Drop {', '.join(clash)}, or drop --all_seeds to "
                       f"evaluate one seed (--seed_index i).")


def evaluate_workdir(agents, workdir, step: Optional[int] = None, episodes: int = 10,
                     seeds: Optional[Sequence[int]] = None, seed_set: str = DEFAULT_SEED_SET, policy: str = "greedy",
                     out: Optional[str] = None, video: Optional[str] = None, max_steps: int = 100_000,
                     seed_index: Optional[int] = None, all_seeds: bool = False) -> dict:
  """Evaluates the agent saved in `workdir` (module docstring), prints one line and writes `out` as JSON.

  `step`: the checkpoint (default: the best by eval return, else the latest). `seeds`: explicit
  episode seeds, overriding `episodes` and `seed_set`. `policy`: 'greedy' (the mode), 'sample', or
  'random' (a uniformly random policy on the same env and seeds: the floor to read the agent against).
  `video`: an mp4 of episode 0 (frame | reconstruction | predicted next frame; LFA only).
  `all_seeds`: every seed's final params instead (`evaluate_all_seeds`, which writes its file there
  or to `out`); it takes none of `step`, `seed_index`, `video`, `seeds`.
  `workdir`: a `layout.Workdir` (bin/evaluate.py opens it once), or its path.
  `agents`: the `lfa_jax.agents` package (bin/evaluate.py passes it).
  Returns the summary; a mistake in the arguments or an unusable workdir raises ValueError or
  CheckpointError.
  """
  check_arguments(episodes, max_steps, seeds, seed_set, all_seeds, step, seed_index, video)
  if all_seeds:
    return evaluate_all_seeds(agents, workdir, episodes, policy, seed_set, max_steps, out)
  seeds = list(seeds) if seeds else None
  wd = layout.Workdir.of(workdir)
  if policy == "random":
    summary = evaluate_random(wd, episodes, seeds, seed_set, max_steps, seed_index)
  else:
    summary = evaluate_seed(agents, wd, seeds, episodes, step, max_steps, seed_set, seed_index, policy, video)
    label = agents.module(wd.algo).summary_label(summary)  # 'greedy policy', or a baseline's algo
    print(f"{summary['env']} ({label}): return {summary['mean']:.1f} +- {summary['std']:.1f} over "
          f"{summary['episodes']} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; "
          f"source {summary['source']}; {seed_text(summary)})")
  summary = dict(summary, seed_set_version=evaluation.SEED_SET_VERSION)
  if out:
    ckpt_lib.write_json_atomic(Path(out), summary)
  return summary


def evaluate_random(workdir, episodes: int = 10, seeds: Optional[Sequence[int]] = None,
                    seed_set: str = DEFAULT_SEED_SET, max_steps: int = 100_000, seed_index: Optional[int] = None,
                    echo: bool = True) -> dict:
  """A uniformly random policy on the env and evaluation seeds of a workdir's run (no params are loaded).

  The episode seeds are those the agent of that seed is evaluated on (`episodes` of `seed_set`,
  from the seed's config); `echo`: print the one-line summary. `workdir`: a `layout.Workdir` (or its path).
  """
  wd = layout.Workdir.of(workdir)
  config = wd.seed_config(wd.seed_at(wd.only_index(seed_index)))
  used_set = "explicit" if seeds else seed_set
  seeds = seeds or evaluation.env_seeds(config, seed_set, episodes)
  policy = evaluation.RandomPolicy(nets.ActionSpec.from_space(envs_lib.action_space_of(config)), seed=seeds[0])
  returns = evaluation.run_episodes(policy, envs_lib.make_env_fn(config), seeds, max_steps)
  summary = {"env": config.env_name, "source": "uniform random policy", "policy": "random", "seed_set": used_set,
             "seeds": [int(s) for s in seeds], "returns": [float(r) for r in returns], "mean": float(np.mean(returns)),
             "std": float(np.std(returns)), "min": float(np.min(returns)), "max": float(np.max(returns)),
             "episodes": len(seeds)}
  if echo:
    print(f"{config.env_name} (random policy): return {summary['mean']:.1f} +- {summary['std']:.1f} over "
          f"{len(seeds)} episodes (min {summary['min']:.1f}, max {summary['max']:.1f}; {seed_text(summary)})")
  return summary


# ----------------------------------------------------------------------------- every seed's final params


def final_eval_name(policy: str, episodes: int, seed_set: str = DEFAULT_SEED_SET) -> str:
  """'greedy_100_dev' and the like: the name of a final evaluation (its file's stem), which names its set."""
  return f"{policy}_{int(episodes)}_{seed_set}"


def parse_final_eval_name(name: str) -> tuple[str, int, str]:
  """(policy, episodes, seed_set) of a `final_eval_name`; ValueError for another text.

  A name without a set (greedy_100) is a file written before the 'dev' set existed: its
  episodes are the 'dev' seeds, so it parses as 'dev'.
  """
  m = _FINAL_EVAL_NAME.fullmatch(str(name))
  legacy = bool(m) and m["seed_set"] is None
  if (not m or m["policy"] not in POLICIES or int(m["episodes"]) < 1
      or (not legacy and m["seed_set"] not in SEED_SETS)
      or (f"{m['policy']}_{int(m['episodes'])}" if legacy
          else final_eval_name(m["policy"], int(m["episodes"]), m["seed_set"])) != name):
    raise UsageError(f"{name!r} is not a final evaluation name: expected <policy>_<episodes>_<set> with policy one "
                     f"of {POLICIES} and set one of {SEED_SETS} (e.g. greedy_100_dev), or an earlier "
                     f"<policy>_<episodes> (dev episodes)")
  return m["policy"], int(m["episodes"]), "dev" if legacy else m["seed_set"]


def final_eval_path(workdir, policy: str, episodes: int, seed_set: str = DEFAULT_SEED_SET) -> Path:
  """<workdir>/final_eval/<policy>_<episodes>_<set>.json: where `evaluate_all_seeds` writes by default."""
  return Path(workdir) / layout.FINAL_EVAL_DIR / f"{final_eval_name(policy, episodes, seed_set)}.json"


def final_eval_command(workdir, policy: str, episodes: int, seed_set: str = DEFAULT_SEED_SET) -> str:
  """The bin/evaluate.py command that writes `final_eval_path(workdir, policy, episodes, seed_set)`."""
  return (f"python bin/evaluate.py --workdir {workdir} --all_seeds --policy {policy} --episodes {int(episodes)} "
          f"--seed_set {seed_set}")


def final_checkpoint(wd: layout.Workdir, seed: int) -> tuple[int, int]:
  """(number, env steps) of the latest finished checkpoint holding `seed`: its final params, not the best."""
  record = wd.params_record(seed)
  if record is not None:  # a params-only pack: the checkpoint its params came from
    return int(record["checkpoint_step"]), int(record["env_steps"])
  checkpointer = ckpt_lib.Checkpointer(wd.path, create=False)
  try:
    step = checkpointer.latest_step()
    if step is None:
      raise ckpt_lib.CheckpointError(f"no finished checkpoint in {checkpointer.directory} (seed {seed})")
    host = checkpointer.restore_host(step)
  finally:
    checkpointer.close()
  return int(step), int(host["env_steps"])


def episode_seeds(wd: layout.Workdir, seed: int, seed_set: str, episodes: int) -> list[int]:
  """The evaluation seeds of training seed `seed` (those every policy of it is evaluated on)."""
  return evaluation.env_seeds(wd.seed_config(seed), seed_set, episodes)


def _earlier_results(path: Path, head: dict) -> dict:
  """The per-seed results of an earlier file at `path` made the same way (`layout.protocol_diff`); {} if not."""
  try:
    old = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError):
    return {}
  return {} if layout.protocol_diff(old, head) else dict(old.get("results", {}))


def _seed_line(seed: int, r: dict, seed_set: str, note: str = "") -> str:
  where = ("no params" if r["checkpoint_step"] is None
           else f"checkpoint {r['checkpoint_step']} at env step {r['env_steps']}")
  span = seed_text({"seeds": r["episode_seeds"], "seed_set": seed_set})
  return (f"seed {seed}: return {r['mean']:.1f} +- {r['std']:.1f} over {len(r['returns'])} episodes "
          f"(min {min(r['returns']):.1f}, max {max(r['returns']):.1f}; {where}; {span}){note}")


def evaluate_all_seeds(agents, workdir, episodes: int = 100, policy: str = "greedy", seed_set: str = DEFAULT_SEED_SET,
                       max_steps: int = 100_000, out=None) -> dict:
  """Every seed of `workdir` (LFA or a baseline; one seed or several) with its final params, written as JSON.

  Each training seed s is evaluated with the params of the latest checkpoint (not the best by
  evaluation return) on its own `episodes` seeds of `seed_set` (those `evaluate_workdir(...,
  seed_index=i)` uses), acting by `policy`: 'greedy', 'sample' (LFA only) or 'random' (a
  uniformly random policy on the same episode seeds; no params). Prints one line per seed and a
  summary line; writes `out` (default `final_eval_path(workdir, policy, episodes, seed_set)`)
  atomically after each seed, so an interrupted run leaves the seeds done ("complete": false).
  Run again, it keeps the seeds of an earlier file with the same policy, episodes, seed set,
  step cap, checkpoint and episode seeds (the evaluation is deterministic), and evaluates the
  rest. Returns what it wrote:

    policy, episodes, seed_set, seed_set_version, max_steps, env, algo, workdir, seeds (training seeds),
    complete, checkpoint_steps {seed: checkpoint number, null for random},
    results {seed: {checkpoint_step, env_steps, source, episode_seeds, returns, mean, std}},
    mean / std (ddof=1; null for one seed) of the per-seed means.
  """
  check_request(episodes, max_steps, None)
  if seed_set not in SEED_SETS:
    raise UsageError(f"--seed_set must be one of {SEED_SETS}, got {seed_set!r}")
  if policy not in POLICIES:
    raise UsageError(f"--policy must be one of {POLICIES}, got {policy!r}")
  if not isinstance(workdir, layout.Workdir) and not Path(workdir).exists():
    raise MissingPathError(f"{workdir} does not exist; pass a training workdir")
  wd = layout.Workdir.of(workdir)
  algo = wd.algo
  if policy != "random" and policy not in agents.module(algo).EVAL_POLICIES:
    raise UsageError("--policy sample is for LFA agents; the baselines evaluate their greedy policy (or random)")
  seeds = wd.seeds
  path = Path(out) if out else final_eval_path(wd, policy, episodes, seed_set)
  head = {"policy": policy, "episodes": int(episodes), "seed_set": seed_set,
          "seed_set_version": evaluation.SEED_SET_VERSION, "max_steps": int(max_steps),
          "env": wd.config.env_name, "algo": algo, "workdir": str(wd.path), "seeds": seeds,
          "checkpoint": "none (random policy)" if policy == "random" else "latest (final params, not the best)"}
  earlier = _earlier_results(path, head) if path.exists() else {}
  results = {}

  def write():
    doc = layout.final_eval_doc(head, seeds, results)
    ckpt_lib.write_json_atomic(path, doc)
    return doc

  for index, seed in enumerate(seeds):
    step, env_steps = (None, None) if policy == "random" else final_checkpoint(wd, seed)
    seeds_of_seed = episode_seeds(wd, seed, seed_set, episodes)
    kept = earlier.get(str(seed))
    if (kept and kept.get("checkpoint_step") == step and kept.get("env_steps") == env_steps
        and kept.get("episode_seeds") == seeds_of_seed):
      results[str(seed)] = kept
      print(_seed_line(seed, kept, seed_set, f"; kept from {path}"), flush=True)
      continue
    if policy == "random":
      summary = evaluate_random(wd, episodes, None, seed_set, max_steps, index, echo=False)
    else:
      summary = evaluate_seed(agents, wd, None, episodes, step, max_steps, seed_set, seed_index=index,
                              policy=policy)
    if summary["seeds"] != seeds_of_seed:  # the evaluators and episode_seeds read the same config
      raise RuntimeError(f"seed {seed}: evaluated on {summary['seeds'][:3]}..., expected {seeds_of_seed[:3]}...")
    results[str(seed)] = {"checkpoint_step": step, "env_steps": env_steps, "source": summary["source"],
                          "episode_seeds": summary["seeds"], "returns": summary["returns"],
                          "mean": summary["mean"], "std": summary["std"]}
    write()
    print(_seed_line(seed, results[str(seed)], seed_set), flush=True)
  doc = write()
  spread = f" +- {doc['std']:.1f} (std over seeds)" if doc["std"] is not None else ""
  print(f"{doc['env']} ({algo}, {policy} policy): mean of {len(seeds)} seed means {doc['mean']:.1f}{spread}, "
        f"{episodes} {seed_set} episodes each, "
        f"{'no params' if policy == 'random' else 'final params (latest checkpoint)'}; wrote {path}", flush=True)
  return doc
