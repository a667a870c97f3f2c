#!/usr/bin/env bash
# The 5-seed Take Cover ablation at the paper's 1M steps on one GPU (issue 6), then its report.
# Needs the cuda extra: pip install -e '.[cuda]'. seed_exec 'auto' is vmap on a GPU.
#   bash scripts/ablate_gpu.sh [workdir]          # same command again resumes
set -euo pipefail
workdir=${1:-runs/ablate_gpu}
python bin/ablate.py --config configs/takecover.py --variants joint,nodp,rnn_pred,fixedrep \
    --seeds 0,42,123,456,789 --workdir "$workdir" --noprogress --seed_exec vmap
python bin/report.py "$workdir" --out results/takecover_gpu
