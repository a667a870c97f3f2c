#!/usr/bin/env bash
# Collects one run's artefacts under a results folder: its log, curves, the final and best params
# (exported without optimiser state), 100-episode evaluations on the report seeds (greedy and sampled,
# final and best), a uniformly random policy on the same seeds, held-out representation health with a
# reconstruction grid, and a video of one evaluation episode (frame | reconstruction | prediction).
#   bash scripts/collect_results.sh runs/defendline results/defendline "Defend the Line, defendline,cpu, seed 0"
set -euo pipefail
run=$1
out=$2
title=${3:-$run}
episodes=${EPISODES:-100}
mkdir -p "$out"
python - "$run" "$out" <<'PY'
import shutil, sys
from lfa_jax.run import layout
shutil.copy(layout.metrics_path(sys.argv[1]), f"{sys.argv[2]}/metrics.jsonl")
PY
python bin/plot.py curves "$run" --out "$out/curve.png" --title "$title: evaluation return"
python bin/plot.py curves "$run" --out "$out/train_curve.png" --key train/episode_return --title "$title: training episodes"
python bin/plot.py rep "$run" --out "$out/rep_curves.png" --title "$title: representation health"
python - "$run" "$out" <<'PY'
import sys
from lfa_jax.run import checkpoint as c
from lfa_jax.run import export
run, out = sys.argv[1], sys.argv[2]
ck = c.Checkpointer(run, create=False)
last, best = ck.latest_step(), ck.best_step()
ck.close()
export.export_params(run, out, step=last)  # the final params, not the best-by-eval
export.export_params(run, f"{out}/best", step=best or last)
print(f"final: checkpoint {last}; best: checkpoint {best}")
PY
python bin/evaluate.py --workdir "$out" --episodes "$episodes" --out "$out/eval_${episodes}_final.json" --video "$out/episode.mp4"
python bin/evaluate.py --workdir "$out" --episodes "$episodes" --policy sample --out "$out/eval_${episodes}_final_sample.json"
python bin/evaluate.py --workdir "$out/best" --episodes "$episodes" --out "$out/eval_${episodes}_best.json"
python bin/evaluate.py --workdir "$out/best" --episodes "$episodes" --policy sample --out "$out/eval_${episodes}_best_sample.json"
python bin/evaluate.py --workdir "$out" --episodes "$episodes" --policy random --out "$out/eval_${episodes}_random.json"
python bin/health.py --workdir "$out" --out "$out/health_final.json" --grid "$out/health_grid_final.png"
