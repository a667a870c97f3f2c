#!/usr/bin/env python
"""Train (or resume) an LFA agent.

  python bin/train.py --config configs/takecover_cpu.py --workdir runs/takecover
  python bin/train.py --config configs/smoke.py --workdir runs/smoke --config.seed=42
  python bin/train.py --config configs/takecover_ppo_stack.py --workdir runs/takecover_ppo_stack

Running again with the same workdir resumes from its latest intact checkpoint. A mistake
(a config value out of range, an unknown config key, an unusable workdir) is one
`error: ...` line and exit status 2.
"""

from absl import app, flags, logging

from lfa_jax import cli, trainer

_CONFIG = cli.define_config_flag()
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints, logs and the resolved config go.", required=True)
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  logging.set_verbosity(logging.INFO)
  if _CONFIG.value.get("algo", "lfa") != "lfa":  # frame-stack baselines: configs/*_{ppo,sac}_stack.py
    from lfa_jax import baselines
    summary = baselines.train(_CONFIG.value, _WORKDIR.value, progress=_PROGRESS.value)
  else:
    summary = trainer.train(_CONFIG.value, _WORKDIR.value, progress=_PROGRESS.value)
  print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in summary.items()})


if __name__ == "__main__":
  cli.run(main)
