"""One-off: rewrites the committed results/ to today's config keys, seed-set labels and config names.

  python scripts/convert_results.py            # rewrites the files in place, prints each one changed
  python scripts/convert_results.py --check    # prints what it would change, writes nothing

What it changes, text files only (no params, no checkpoint, nothing removed):

* every config.json under results/ gets each key of `lfa_jax.config.default_config()` it lacks, with
  the value the run trained with (`RUN_VALUES`: the behaviour before the key existed), so every
  saved config holds every key and loads without filling anything in;
* every evaluation file that says seed_set 'report' without seed_set_version was written before the
  'dev' set existed and holds what are now the 'dev' episodes: it says 'dev' and seed_set_version 2;
* a run folder of seeds.json whose seed's metrics.jsonl sits at its top (an older loop's fork) gets
  that log at seed_<s>/metrics.jsonl too, where today's layout reads it;
* the READMEs' `--config configs/<env>_cpu.py` (a config file that no longer exists) name the
  preset they load, `configs/experiment.py:<env>,cpu`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
from pathlib import Path

from lfa_jax import config as config_lib

ROOT = Path(__file__).resolve().parents[1]

# The value each key added to the default config since these runs were trained had in them: what the code did
# before the key existed (the feature off, or its former fixed value).
RUN_VALUES = {
    "algo": "lfa",  # every run before `algo` existed was LFA
    "env.frame_stack": 1,  # no stack: LFA's input
    "eval.health_frames": 0,  # no rep/* metrics were logged
    "eval.policy": "greedy",  # in-training evaluations acted on the policy's mode
    "log.machine": "",
    "log.pretrain_checkpoint_every": 0,  # Stage 1 saved at its end only
    "loss.free_bits": 0.0,  # the plain KL
    "loss.recon_sigma": 0.1,  # unused under loss.recon 'bce'; the Gaussian's first std
    "loss.rep_critic_scale": 1.0,  # the policy term kept the critic's full regression
    "net.init_action_mean": [],  # a zero initial mean
    "net.input_norm": "none",  # pixels / 255
    "net.pred_residual": False,  # MLP(z_t, a_t), the paper's predictor
    "optim.anneal_lr": False,  # constant step sizes
    "optim.pred_lr_scale": 1.0,
    "optim.pretrain_anneal_lr": False,
    "optim.pretrain_lr_scale": 1.0,
    "sac.batch": 256,  # the sac.* fields are unused by LFA; today's defaults
    "sac.init_alpha": 0.1,
    "sac.learning_starts": 10_000,
    "sac.target_entropy_scale": 0.98,
    "sac.tau": 0.005,
    "sac.update_every": 1,
    "train.max_nonfinite_steps": 0,  # no divergence limit
    "train.pretrain_batch": 0,  # Stage 1 batches of train.rep_batch
    "train.seed_exec": "loop",  # one seed on a CPU
    "train.target_kl": 0.0,  # no PPO early stop
}
# The 'dev' seeds' name in evaluation files written before the 'dev' set existed.
OLD_DEV_NAME = "report"
SEED_SET_VERSION = 2
README_NAMES = {f"configs/{env}_cpu.py": f"configs/experiment.py:{env},cpu"
                for env in ("takecover", "carracing", "defendline")}
README_SENTENCES = {
    ("(`configs/defendline_cpu.py` still loads: it is the preset `defendline,cpu`, which a command\n"
     "names as `configs/experiment.py:defendline,cpu` today.) "):
    "(The run's config file of that time is the preset `defendline,cpu` today.) ",
    ("its workdir has the older single-run layout, which the\ncurrent code evaluates and plots"):
    ("its folder is an exported one (config.json, params/ and the run's\nmetrics.jsonl), which the "
     "current code evaluates and plots"),
}


def _flat(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def _dump(obj, like: str, sort_keys: bool) -> str:
  """JSON with indent 2 (config.json: sorted keys, as the loop writes it; else in the file's order), ending as the
  file it replaces did."""
  return json.dumps(obj, indent=2, sort_keys=sort_keys) + ("\n" if like.endswith("\n") else "")


def convert_config(doc: dict) -> list[str]:
  """Adds the missing keys to a saved config dict in place; returns them."""
  default = _flat(json.loads(json.dumps(config_lib.default_config().to_dict(), default=list)))
  have = _flat(doc)
  unknown = sorted(set(have) - set(default))
  if unknown:
    raise SystemExit(f"unknown keys {unknown}: not a config this script knows")
  added = sorted(set(default) - set(have))
  for key in added:
    if key not in RUN_VALUES:
      raise SystemExit(f"no recorded run value for {key}: add it to RUN_VALUES")
    node = doc
    *groups, leaf = key.split(".")
    for g in groups:
      node = node.setdefault(g, {})
    node[leaf] = RUN_VALUES[key]
  return added


def convert_eval(doc: dict) -> bool:
  if isinstance(doc, dict) and doc.get("seed_set") == OLD_DEV_NAME and doc.get("seed_set_version") is None:
    doc["seed_set"], doc["seed_set_version"] = "dev", SEED_SET_VERSION
    return True
  return False


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--check", action="store_true", help="print what would change; write nothing")
  args = parser.parse_args()
  files = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.split()
  for name in files:
    path = ROOT / name
    if path.name == "seeds.json" and (path.parent / "metrics.jsonl").exists():
      for seed in json.loads(path.read_text())["seeds"]:
        dest = path.parent / f"seed_{seed}" / "metrics.jsonl"
        if not dest.exists():
          print(f"{dest.relative_to(ROOT)}: copied from {name.rsplit('/', 1)[0]}/metrics.jsonl")
          if not args.check:
            dest.parent.mkdir(exist_ok=True)
            shutil.copy2(path.parent / "metrics.jsonl", dest)
    elif path.suffix == ".json":
      text = path.read_text()
      doc = json.loads(text)
      if path.name == "config.json":
        changed = convert_config(doc)
        what = f"added {', '.join(changed)}"
      else:
        changed = convert_eval(doc)
        what = "seed_set 'report' (before seed_set_version) -> 'dev', seed_set_version 2"
      if changed:
        print(f"{name}: {what}")
        if not args.check:
          path.write_text(_dump(doc, text, sort_keys=path.name == "config.json"))
    elif path.name == "README.md":
      text = new = path.read_text()
      for old, now in {**README_SENTENCES, **README_NAMES}.items():
        new = new.replace(old, now)
      if new != text:
        print(f"{name}: config names -> presets")
        if not args.check:
          path.write_text(new)


if __name__ == "__main__":
  main()
