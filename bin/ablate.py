#!/usr/bin/env python
"""The paper's ablations (Table 4) and baselines (Table 5): every variant, all seeds of a variant in one process.

  python bin/ablate.py --config configs/experiment.py:takecover,cpu --variants joint,nodp,rnn_pred,fixedrep \\
      --seeds 0,42,123,456,789 --workdir runs/ablate
  python bin/ablate.py --config configs/experiment.py:takecover,cpu --variants ppo_stack,sac_stack \\
      --seeds 0,42,123,456,789 --workdir runs/ablate
  python bin/report.py runs/ablate        # -> ablations.md (Table 4) and baselines.md (Table 5)

A variant is one of LFA's (joint, nodp, rnn_pred, fixedrep) or a frame-stack baseline
(ppo_stack, sac_stack): `--config` is always the LFA experiment, and a baseline runs on it
through `lfa_jax.config.baseline_config` (same env, seeds, budget and evaluation, a 4-frame
stack, no Stage 1), so every row of a table shares the overrides given here.

Variants run one after another; the seeds of a variant train together in one training loop
(`lfa_jax.run.loop`), with the seed axis run as `--seed_exec` (default: the config's
train.seed_exec, 'auto' = loop on CPU, vmap on a GPU). Each variant has its own workdir
`<workdir>/<variant>/` with `seed_<s>/metrics.jsonl` per seed and `summary.json` (its wall-clock). Running the same
command again resumes: finished variants are skipped, an interrupted one continues from its
latest checkpoint. Config overrides apply to every variant: `--config.train.total_steps=50000`.
The orchestration is `lfa_jax.run.ablate`.

`--launcher ray` runs the variants at once as Ray tasks, one per variant (or per seed:
`--group_seeds seed`), on a local cluster of this machine or, with `--address`, on a cluster
(docs/cluster.md); the folders are the same and bin/report.py reads them the same way:

  python bin/ablate.py --config configs/experiment.py:smoke --variants joint,nodp --seeds 0,1 \\
      --workdir runs/grid --launcher ray --num_cpus 2
"""

from absl import app, flags

from lfa_jax import agents
from lfa_jax.run import ablate
from lfa_jax.run import grid
from lfa_jax import cli
from lfa_jax import config as config_lib

_CONFIG = cli.define_config_flag()  # the LFA experiment every variant runs on
_VARIANTS = flags.DEFINE_list("variants", ["joint", "nodp", "rnn_pred", "fixedrep"], "Variants to train, in order.")
_SEEDS = flags.DEFINE_list("seeds", ["0", "42", "123", "456", "789"], "Seeds of every variant.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Parent folder: one subfolder per variant.", required=True)
_SEED_EXEC = flags.DEFINE_enum("seed_exec", None, ["auto", *config_lib.SEED_EXECS],
                               "How the seed axis runs (default: the config's train.seed_exec).")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar.")
_STOP_AFTER = flags.DEFINE_enum("stop_after", None, list(ablate.STOP_STAGES),
                                "Stop an LFA variant (checkpoint saved, exit status 1) when this stage ends, e.g. "
                                "'pretrain' to end a session where a resume on another machine loses nothing; "
                                "the same command without it resumes.")
_GRID = grid.define_flags()


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  cli.show_project_info()  # the package's INFO lines; libraries' stay at --verbosity
  options = grid.options(_GRID)
  workdir = _WORKDIR.value if options is None else grid.storage_root(_WORKDIR.value, options.storage)
  return ablate.run(agents.make_agent, _CONFIG.value, _VARIANTS.value, _SEEDS.value, workdir, _PROGRESS.value,
                    _SEED_EXEC.value, _STOP_AFTER.value, grid_options=options)


if __name__ == "__main__":
  cli.run(main)
