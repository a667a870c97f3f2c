#!/usr/bin/env bash
# The headline runs of one environment: its frozen preset over fresh training seeds, one seed at a time,
# then one merged multi-seed folder with its evaluations, health, curves and statistics (docs/headline.md).
#
#   bash scripts/headline.sh takecover            # train: run or resume every seed (the default step)
#   STOP_AFTER=pretrain bash scripts/headline.sh takecover train   # each seed stops at the end of Stage 1
#   bash scripts/headline.sh takecover pack       # resume packs (unfinished) or params-only packs (finished)
#   bash scripts/headline.sh takecover report     # merge the finished seeds into results/takecover/headline/
#
# Environments and seeds: takecover (takecover,cpu; 11 22 33 44 55), defendline (defendline,cpu; 11 22 33),
# carracing (carracing,cpu; 11 22 33). Each seed trains in $ROOT/runs/headline/<env>/s<seed>
# (bin/train.py; the same command resumes it). A seed whose run folder is absent (a new machine) starts
# from its committed pack in $ROOT/packs/headline/<env>/s<seed>: a resume pack is copied and resumed, a
# params-only pack means the seed is finished. `pack` packs each local run there without its replay:
# exact at the end of Stage 1 (the random frames are collected again and checked against their sha256);
# in Stage 2 the replay starts empty and the resume is not the uninterrupted run, so an LFA seed
# should finish Stage 2 in the session that starts it. `report` merges the finished seeds (bin/merge.py) into $ROOT/results/<env>/headline and
# writes there: per seed 100 greedy, 100 sampled and 100 uniformly random episodes of the final params
# on the 'report' episode seeds (final_eval/), each seed's health and health grid (health/), the
# learning curve with a 95% band over seeds (curve.png), and bin/report.py's statistics over seeds
# with each seed's wall clock, CPU model and compute dtype (baselines.md, .csv, .png).
#
# Knobs, for a try-out (defaults in brackets): PRESET [<env>,cpu], SEEDS [the env's], ROOT [the
# checkout], EPISODES [100], HEALTH_FRAMES [1024], STOP_AFTER [none], PARTIAL=1 (report the finished
# seeds even if some are not). The whole thing on the toy task, 2 seeds, into /tmp:
#   PRESET=smoke SEEDS="1 2" ROOT=/tmp/hl EPISODES=3 HEALTH_FRAMES=64 bash scripts/headline.sh takecover train
#   (then the same with pack and report)
set -euo pipefail
cd "$(dirname "$0")/.."
# This checkout's package first, so a worktree runs its own code even when another checkout is installed.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
# This checkout's package first, so a worktree at the frozen commit runs its own code even when
# another checkout is installed in editable mode.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

env=${1:-}
step=${2:-train}
case $env in
  takecover) default_seeds="11 22 33 44 55" ;;
  defendline|carracing) default_seeds="11 22 33" ;;
  *) echo "usage: $0 takecover|defendline|carracing [train|pack|report] (got environment '${env}')" >&2; exit 2 ;;
esac
preset=${PRESET:-$env,cpu}
seeds=${SEEDS:-$default_seeds}
root=${ROOT:-.}
episodes=${EPISODES:-100}
health_frames=${HEALTH_FRAMES:-1024}
runs=$root/runs/headline/$env
packs=$root/packs/headline/$env
out=$root/results/$env/headline
config=configs/experiment.py:$preset
for seed in $seeds; do
  [[ $seed =~ ^[0-9]+$ ]] || { echo "SEEDS must be whole numbers separated by spaces, got '$seeds'" >&2; exit 2; }
done
if [[ -n ${STOP_AFTER:-} && ${STOP_AFTER} != pretrain && ${STOP_AFTER} != collect ]]; then
  echo "STOP_AFTER must be pretrain or collect (the stages before Stage 2), got '${STOP_AFTER}'" >&2
  exit 2
fi

source scripts/lib/runs.sh  # stage_of, past_stage1, is_params_pack, replace_dir, bring_in

finished() {  # whether seed $1 is finished, here or in its committed pack
  local seed=$1
  [[ $(stage_of "$runs/s$seed") == done ]] || is_params_pack "$packs/s$seed"
}

train_seed() {
  local seed=$1 dir=$runs/s$seed
  if [[ $(bring_in "seed $seed" "$dir" "$packs/s$seed") == finished ]]; then return 0; fi
  echo "seed $seed: training $config in $dir"
  python bin/train.py --config "$config" --config.seed="$seed" --workdir "$dir" --noprogress \
    ${STOP_AFTER:+--stop_after "$STOP_AFTER"}
}

pack_seed() {
  local seed=$1 dir=$runs/s$seed pack=$packs/s$seed stage
  if [[ ! -d $dir ]]; then
    echo "seed $seed: no run folder $dir here; its pack (if any) stays"
    return 0
  fi
  stage=$(stage_of "$dir")
  if pgrep -f -- "--workdir $dir( |$)" > /dev/null; then
    echo "seed $seed is still training in $dir; stop it first (kill -TERM its process, wait for it to exit)" >&2
    return 1
  fi
  if [[ $stage == done ]]; then
    if is_params_pack "$pack"; then
      echo "seed $seed: finished, its params-only pack $pack is already there"
      return 0
    fi
    rm -rf "$pack.new"
    python bin/pack.py --workdir "$dir" --out "$pack.new" --params_only
  else
    if [[ $(past_stage1 "$dir") == 1 ]]; then  # at the end of Stage 1 a resume is exact; later it is not
      echo "warning: seed $seed is in Stage 2: its resume pack has no replay and a resume from it is not the" \
        "uninterrupted run (docs/faults.md); finish Stage 2 in one session, or stop at STOP_AFTER=pretrain" >&2
    fi
    rm -rf "$pack.new"
    python bin/pack.py --workdir "$dir" --out "$pack.new"
  fi
  mkdir -p "$packs"
  replace_dir "$pack.new" "$pack"
}

report() {
  local done_seeds=() missing=() seed
  for seed in $seeds; do
    if finished "$seed"; then done_seeds+=("$seed"); else missing+=("$seed"); fi
  done
  if (( ${#missing[@]} )); then
    if [[ ${PARTIAL:-0} != 1 ]]; then
      echo "seeds ${missing[*]} are not finished: train them first (or PARTIAL=1 to report ${done_seeds[*]:-none})" >&2
      return 1
    fi
    echo "warning: reporting seeds ${done_seeds[*]:-none} only; ${missing[*]} not finished" >&2
  fi
  if (( ${#done_seeds[@]} < 2 )); then
    echo "a report over seeds needs two or more finished seeds, got ${#done_seeds[@]}" >&2
    return 1
  fi
  for seed in "${done_seeds[@]}"; do  # a seed finished here gets its params-only pack, which merge reads
    is_params_pack "$packs/s$seed" || pack_seed "$seed"
  done
  local want have
  want=$(printf '%s\n' "${done_seeds[@]}" | sort -n | tr '\n' ' ')
  have=$([[ -f $out/seeds.json ]] && python -c 'import json, sys; print(" ".join(map(str, sorted(
    json.load(open(sys.argv[1]))["seeds"]))))' "$out/seeds.json" || true)
  if [[ "$have " != "$want" ]]; then
    rm -rf "$out.new"
    mkdir -p "$(dirname "$out")"
    python bin/merge.py --out "$out.new" $(for s in "${done_seeds[@]}"; do echo "$packs/s$s"; done)
    if [[ -d $out ]]; then  # a seed more: keep the earlier seeds' evaluations and health, not redo them
      mkdir -p "$out.new/final_eval"
      for f in "$out"/final_eval/*.json; do [[ -e $f ]] && cp "$f" "$out.new/final_eval/"; done
      if [[ -d $out/health ]]; then cp -r "$out/health" "$out.new/health"; fi
    fi
    replace_dir "$out.new" "$out"
  fi
  for policy in greedy sample random; do  # evaluates only the seeds its file lacks
    python bin/evaluate.py --workdir "$out" --all_seeds --policy "$policy" --episodes "$episodes" --seed_set report
  done
  mkdir -p "$out/health"
  for seed in "${done_seeds[@]}"; do
    if [[ ! -f $out/health/s$seed.json ]]; then
      python bin/health.py --workdir "$packs/s$seed" --frames "$health_frames" --out "$out/health/s$seed.json" \
        --grid "$out/health/s${seed}_grid.png"
    fi
  done
  python bin/plot.py curves "$out" --out "$out/curve.png" --title "$env, $preset: eval/return_mean over seeds"
  name() { python -c 'import sys; from lfa_jax.run import evaluate; print(evaluate.final_eval_name(sys.argv[1], int(sys.argv[2]), "report"))' "$1" "$2"; }
  python bin/report.py "$out" --out "$out" --returns "final_eval:$(name greedy "$episodes")" \
    --extra_rows "joint:$(name sample "$episodes")=LFA (sampled policy),joint:$(name random "$episodes")=Uniform random"
}

case $step in
  train) for seed in $seeds; do train_seed "$seed"; done ;;
  pack) for seed in $seeds; do pack_seed "$seed"; done ;;
  report) report ;;
  *) echo "usage: $0 $env [train|pack|report] (got step '$step')" >&2; exit 2 ;;
esac
