#!/usr/bin/env bash
# The paper's Tables 4 and 5 at its 1M steps and 5 seeds on one GPU, then their reports:
# LFA's variants and the frame-stack baselines on Take Cover, CarRacing and Defend the Line.
# Needs the cuda extra: pip install -e '.[cuda]'. --seed_exec vmap: every variant's seeds
# share one vmapped update (LFA: a stacked train state; baselines: lockstep runs).
#   bash scripts/ablate_gpu.sh [workdir] [envs]    # same command again resumes
#   bash scripts/ablate_gpu.sh runs/gpu takecover  # one environment
set -euo pipefail
workdir=${1:-runs/ablate_gpu}
envs=${2:-takecover carracing defendline}
roots=()
for env in $envs; do
  python bin/ablate.py --config "configs/experiment.py:$env" \
      --variants joint,nodp,rnn_pred,fixedrep,ppo_stack,sac_stack \
      --seeds 0,42,123,456,789 --workdir "$workdir/$env" --noprogress --seed_exec vmap
  roots+=("$workdir/$env")
done
python bin/report.py "${roots[@]}" --out results/gpu
