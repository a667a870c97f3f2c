"""Frame-stack baselines in LFA's harness: `ppo_stack` and `sac_stack` (SPEC, paper table 5).

Both take `env.frame_stack` frames as input channels of LFA's encoder CNN and run
on the same envs, seeds, evaluation, checkpoints and metrics as LFA. `config.algo`
picks the algorithm; `train(config, workdir)` and `evaluate(workdir, seeds)`
dispatch on it.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from lfa_jax.config import BASELINES


def module(algo: str):
  """The module of a baseline algo."""
  if algo == "ppo_stack":
    from lfa_jax.baselines import ppo_stack
    return ppo_stack
  if algo == "sac_stack":
    from lfa_jax.baselines import sac_stack
    return sac_stack
  raise ValueError(f"{algo!r} is not a frame-stack baseline; expected one of {BASELINES}")


def train(config, workdir: str, progress: bool = True) -> dict:
  return module(config.algo).train(config, workdir, progress)


def evaluate(workdir, seeds: Optional[Sequence[int]] = None, episodes: int = 10, step: Optional[int] = None,
             max_steps: int = 100_000, seed_set: str = "report") -> dict:
  """Deterministic returns of a baseline workdir's checkpoint (best by eval return, else the latest).

  Without `seeds`, `episodes` seeds of `seed_set` ('report' or 'select', see `lfa_jax.evaluation`);
  the summary's seed_set is 'explicit' when `seeds` are given.
  """
  from lfa_jax import checkpoint as ckpt_lib
  from lfa_jax import evaluation
  from lfa_jax import networks as nets
  from lfa_jax import trainer as lfa_trainer
  from lfa_jax.baselines import common, framestack
  algo = ckpt_lib.saved_algo(ckpt_lib.load_config_dict(workdir))
  mod = module(algo)
  config, params, source = mod.load(workdir, step)
  if seeds is None:
    seeds = evaluation.env_seeds(config, seed_set, episodes)
  else:
    seed_set = "explicit"
  spec = nets.ActionSpec.from_space(common.action_space_of(config))
  low = None if spec.discrete else np.asarray(spec.low)
  high = None if spec.discrete else np.asarray(spec.high)
  returns = framestack.evaluate_stacked(mod.act_deterministic, params, lfa_trainer.make_env_fn(config), seeds,
                                        int(config.env.frame_stack), low, high, max_steps=max_steps)
  return {"env": config.env_name, "algo": algo, "source": source, "seed_set": seed_set, "seeds": [int(s) for s in seeds],
          "returns": [float(r) for r in returns], "mean": float(np.mean(returns)), "std": float(np.std(returns)),
          "min": float(np.min(returns)), "max": float(np.max(returns)), "episodes": len(seeds)}


from lfa_jax.multiseed import SEEDS_FILE, SUMMARY_FILE  # noqa: E402  the layout of an LFA variant folder


def train_seeds(config, seeds: Sequence[int], workdir, progress: bool = True, seed_exec: Optional[str] = None) -> dict:
  """Trains `config` once per seed into `<workdir>/seed_<s>/` (each a full workdir of one run).

  `workdir` gets the layout of a `bin/ablate.py` variant folder, which `bin/report.py` reads:
  config.json, seeds.json, summary.json (per-seed env steps, evaluations and wall-clock) and
  `seed_<s>/metrics.jsonl`. `seed_exec` (default: the config's train.seed_exec; 'auto' is
  'loop' on CPU, 'vmap' on an accelerator, as for LFA, bin/bench_seeds.py):

  * 'loop': the seeds train one after another, each as `train` would alone;
  * 'vmap' / 'map': the seeds train side by side (`common.run_lockstep`), each with its own
    envs, replay and checkpoints, and one update, vmapped or `lax.map`ped over the seed
    axis, serves all of them whenever they each have a batch.

  Running again resumes: finished seeds return at once, an interrupted one continues from its
  checkpoint (with any seed_exec). Returns the folder summary, with "stopped" set when a
  signal stopped the run.
  """
  import json
  from pathlib import Path

  import jax

  from lfa_jax import checkpoint as ckpt_lib
  from lfa_jax import config as config_lib
  from lfa_jax import hardware
  from lfa_jax import multiseed
  from lfa_jax.baselines import common

  if config.algo not in BASELINES:
    raise ValueError(f"config algo is {config.algo!r}; train_seeds trains the baselines {BASELINES}")
  seed_exec = multiseed.resolve_seed_exec(seed_exec or config.train.seed_exec)
  seeds = multiseed.check_seeds(seeds)
  root = Path(workdir)
  config = hardware.resolve_config(config, root)  # before the networks and config.json
  ckpt_lib.write_config(root, config)  # refuses a folder of another algo or config
  seeds_path = root / SEEDS_FILE
  if seeds_path.exists() and json.loads(seeds_path.read_text())["seeds"] != seeds:
    raise ckpt_lib.CheckpointError(f"{root} holds seeds {json.loads(seeds_path.read_text())['seeds']}, not {seeds}; "
                                   f"pass the same --seeds to resume, or use a new --workdir")
  multiseed._write_json(seeds_path, {"seeds": seeds})

  def seed_config(s):
    return config_lib.validate(multiseed.seed_config(config, s))

  runs, stopped = {}, False
  if seed_exec == "loop":
    for s in seeds:
      runs[s] = train(seed_config(s), str(root / f"seed_{s}"), progress)
      stopped = bool(runs[s].get("stopped"))
      if stopped:
        break
  else:
    mod = module(config.algo)
    trainers = []
    try:
      for s in seeds:
        trainers.append(mod.Trainer(seed_config(s), str(root / f"seed_{s}"), progress=False))
    except BaseException:
      for t in trainers:
        t.close()
      raise
    for s, out in zip(seeds, common.run_lockstep(trainers, mod.make_update(config, seed_exec), progress)):
      runs[s] = out
    stopped = any(r["stopped"] for r in runs.values())
  summary = {"algo": config.algo, "variant": config.algo, "env_name": config.env_name, "seeds": seeds,
             "seed_exec": seed_exec, "backend": jax.default_backend(), "total_steps": int(config.train.total_steps),
             "env_steps": min((int(runs[s]["env_steps"]) for s in seeds if s in runs), default=0)
             if len(runs) == len(seeds) else 0,
             "wall_s": (sum(float(r["wall_s"]) for r in runs.values()) if seed_exec == "loop"
                        else max(float(r["wall_s"]) for r in runs.values())),
             "last_eval": {str(s): r["last_eval"] for s, r in runs.items()},
             "best_eval": {str(s): r["best_eval"] for s, r in runs.items()}}
  multiseed._write_json(root / SUMMARY_FILE, summary)
  return dict(summary, stopped=stopped)

