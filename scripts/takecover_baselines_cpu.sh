#!/bin/bash
# Table 5 rows on CPU: ppo_stack and sac_stack at the budget of the Take Cover ablation in
# results/takecover/README.md (20k agent steps per seed, 5 seeds), into the same runs/ablate, so
# that `python bin/report.py runs/ablate` pairs them with its joint seeds. SAC's random steps
# before its first update (sac.learning_starts) are LFA's Stage 1 random steps here: 4,000.
# Resumable: run it again after an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."
python bin/ablate.py --config configs/experiment.py:takecover,cpu --variants ppo_stack,sac_stack \
  --seeds 0,42,123,456,789 --workdir "${1:-runs/ablate}" --noprogress \
  --config.train.total_steps=20000 --config.train.pretrain_steps=4000 \
  --config.train.pretrain_epochs=2 --config.eval.every=4000 \
  --config.train.replay_capacity=20000 --config.log.checkpoint_every=8000 \
  --config.sac.learning_starts=4000
