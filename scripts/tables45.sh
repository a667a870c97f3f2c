#!/usr/bin/env bash
# The Table 4 (ablations) and Table 5 (baselines) grid of issue 42: every piece at 50,000 agent steps over
# five training seeds, run or resumed, packed, evaluated and reported (docs/tables45.md).
#
#   bash scripts/tables45.sh train     # run or resume every piece (the default step)
#   bash scripts/tables45.sh pack      # params-only packs (finished pieces) or resume packs (unfinished)
#   bash scripts/tables45.sh report    # report-episode evaluations and bin/report.py's tables
#
# Pieces: the LFA variants joint, fixedrep, nodp, rnn_pred (Table 4) and the frame-stack baselines
# ppo_stack, sac_stack (Table 5). Each piece trains its seeds together in one process (the seed axis) in
# $ROOT/runs/tables45/<piece>; the LFA variants through bin/train.py on the preset <PRESET>,<variant>, the
# baselines through bin/ablate.py on the LFA preset (the same env, seeds, budget and evaluation). The
# variants whose Stage 1 is joint's computation (tests/agents/test_stage1_sharing.py: fixedrep) start
# from joint's Stage 1 checkpoint (bin/train.py --start_from): joint runs Stage 1 and stops there, each
# of those variants is forked from it and trained, then joint goes on with its Stage 2. nodp and rnn_pred
# have other Stage 1 losses and networks and run their own Stage 1.
#
# Resuming: the same command resumes an interrupted piece from its latest checkpoint. A piece whose run
# folder is absent (a new machine) starts from its committed pack in $ROOT/packs/tables45/<piece>: a resume
# pack is copied in and resumed, a params-only pack means the piece is finished. A resume pack has no
# replay: exact at the end of LFA's Stage 1, not in Stage 2 (docs/faults.md); sac_stack cannot resume
# without its replay, so it is not resume-packed. `report` evaluates each finished piece's final params
# (every seed, EPISODES greedy episodes on the 'report' episode seeds; joint also sampled and uniformly
# random on the same episodes) in its params-only pack and writes bin/report.py's tables into
# $ROOT/results/<env>/tables45/ (paired by seed against joint, Bonferroni, Cohen's d, 95% CIs, IQM).
#
# Knobs, for a try-out (defaults in brackets): PRESET [takecover,cpu], SEEDS [0 42 123 456 789], ROOT [the
# checkout], EPISODES [100], TOTAL_STEPS [50000], PIECES [all six], PLAN=1 (print bin/plan.py's estimate of
# each piece first; it times the networks at full size, minutes per piece, and does not cover sac_stack),
# PARTIAL=1 (report the finished pieces even if some are not), OVERRIDES [none] (more --config.KEY=VALUE
# flags, given to every piece). The whole thing on the toy task, cut to a few thousand steps, into /tmp:
#   export PRESET=smoke SEEDS="0 1" ROOT=/tmp/t45 EPISODES=3 TOTAL_STEPS=1536 OVERRIDES="--config.train.pretrain_steps=512
#     --config.train.pretrain_epochs=1 --config.eval.every=512 --config.eval.episodes=2 --config.log.checkpoint_every=512"
#   bash scripts/tables45.sh train && bash scripts/tables45.sh pack && bash scripts/tables45.sh report
set -euo pipefail
cd "$(dirname "$0")/.."
# This checkout's package first, so a worktree runs its own code even when another checkout is installed.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

step=${1:-train}
preset=${PRESET:-takecover,cpu}
env=${preset%%,*}
seeds=${SEEDS:-0 42 123 456 789}
root=${ROOT:-.}
episodes=${EPISODES:-100}
total=${TOTAL_STEPS:-50000}
all_pieces="joint fixedrep nodp rnn_pred ppo_stack sac_stack"
pieces=${PIECES:-$all_pieces}
read -r -a overrides <<< "${OVERRIDES:-}"
for flag in "${overrides[@]}"; do
  [[ $flag == --config.?*=* ]] || { echo "OVERRIDES must be --config.KEY=VALUE flags separated by spaces, got '$flag'" >&2; exit 2; }
done
shares_stage1="fixedrep"  # Stage 1 equal to joint's, bit for bit: tests/agents/test_stage1_sharing.py
runs=$root/runs/tables45
packs=$root/packs/tables45
out=$root/results/$env/tables45
for seed in $seeds; do
  [[ $seed =~ ^[0-9]+$ ]] || { echo "SEEDS must be whole numbers separated by spaces, got '$seeds'" >&2; exit 2; }
done
seed_list=$(echo $seeds | tr ' ' ',')
[[ $total =~ ^[0-9]+$ ]] || { echo "TOTAL_STEPS must be a whole number of agent steps, got '$total'" >&2; exit 2; }
[[ $episodes =~ ^[0-9]+$ ]] || { echo "EPISODES must be a whole number, got '$episodes'" >&2; exit 2; }
for piece in $pieces; do
  [[ " $all_pieces " == *" $piece "* ]] || { echo "PIECES: unknown piece '$piece'; expected some of: $all_pieces" >&2; exit 2; }
done

is_baseline() { [[ $1 == ppo_stack || $1 == sac_stack ]]; }
wants() { [[ " $pieces " == *" $1 "* ]]; }

source scripts/lib/runs.sh  # stage_of, past_stage1, at_stage1_end, latest_checkpoint, is_params_pack, replace_dir, bring_in

finished() {  # whether piece $1 is finished, here or in its committed pack
  [[ $(stage_of "$runs/$1") == done ]] || is_params_pack "$packs/$1"
}

running() {  # whether a training process of piece $1 is running on this machine
  if is_baseline "$1"; then
    pgrep -f -- "--variants $1 --seeds [^ ]+ --workdir $runs( |$)" > /dev/null
  else
    pgrep -f -- "--workdir $runs/$1( |$)" > /dev/null
  fi
}

train_lfa() {  # bin/train.py for LFA variant $1 in its run folder, extra flags after it
  local variant=$1
  shift
  python bin/train.py --config "configs/experiment.py:$preset,$variant" --config.train.total_steps="$total" \
    ${overrides[@]+"${overrides[@]}"} --seeds "$seed_list" --workdir "$runs/$variant" --noprogress "$@"
}

train_baseline() {
  python bin/ablate.py --config "configs/experiment.py:$preset" --config.train.total_steps="$total" \
    ${overrides[@]+"${overrides[@]}"} --variants "$1" --seeds "$seed_list" --workdir "$runs" --noprogress
}

joint_stage1() {  # joint's Stage 1, stopped at its end unless joint is already there or past it
  local dir=$runs/joint
  if [[ $(bring_in joint "$runs/joint" "$packs/joint") == finished ]]; then return 0; fi
  if [[ -f $dir/summary.json ]] && { at_stage1_end "$dir" || [[ $(past_stage1 "$dir") == 1 ]]; }; then
    return 0
  fi
  echo "joint: Stage 1 of seeds $seed_list in $dir"
  train_lfa joint --stop_after pretrain
}

train_shared() {  # variant $1 from joint's Stage 1 checkpoint (or on from its own checkpoints)
  local variant=$1 dir=$runs/$1 joint=$runs/joint
  if [[ $(bring_in "$variant" "$runs/$variant" "$packs/$variant") == finished ]]; then return 0; fi
  if [[ -d $dir/checkpoints ]]; then
    echo "$variant: resuming in $dir"
    train_lfa "$variant"
  elif [[ -d $joint/checkpoints ]] && at_stage1_end "$joint"; then
    local at
    at=$(latest_checkpoint "$joint")
    echo "$variant: starting from joint's Stage 1 (checkpoint $at of $joint)"
    train_lfa "$variant" --start_from "$joint" --start_step "$at"
  else
    # Joint is past its Stage 1 (or only its params are here): the variant's own Stage 1 is the same
    # computation bit for bit (the test above), so it runs it and only the wall clock is lost.
    echo "warning: $variant: joint's Stage 1 checkpoint is not at hand (joint is past it); $variant runs its own" \
      "Stage 1, which equals joint's (tests/agents/test_stage1_sharing.py)" >&2
    train_lfa "$variant"
  fi
}

train_piece() {
  local piece=$1
  if [[ $(bring_in "$piece" "$runs/$piece" "$packs/$piece") == finished ]]; then return 0; fi
  echo "$piece: seeds $seed_list in $runs/$piece"
  if is_baseline "$piece"; then train_baseline "$piece"; else train_lfa "$piece"; fi
}

plan() {  # bin/plan.py's estimate for each piece asked for (one seed; the seed axis runs them together)
  local piece spec
  for piece in $pieces; do
    if [[ $piece == sac_stack ]]; then
      echo "plan: sac_stack: bin/plan.py does not cover sac_stack"
      continue
    fi
    spec=$preset,$piece
    echo "plan: $piece: python bin/plan.py --config configs/experiment.py:$spec --set train.total_steps=$total"
    python bin/plan.py --config "configs/experiment.py:$spec" --set "train.total_steps=$total" \
      $(for flag in ${overrides[@]+"${overrides[@]}"}; do echo "--set ${flag#--config.}"; done)
  done
}

train() {
  if [[ ${PLAN:-0} == 1 ]]; then plan; fi
  local piece shared=()
  for piece in $shares_stage1; do
    if wants "$piece" && [[ $(bring_in "$piece" "$runs/$piece" "$packs/$piece") != finished ]]; then shared+=("$piece"); fi
  done
  if wants joint || (( ${#shared[@]} )); then joint_stage1; fi
  for piece in "${shared[@]}"; do train_shared "$piece"; done
  for piece in $pieces; do
    if [[ " $shares_stage1 " != *" $piece "* ]]; then train_piece "$piece"; fi
  done
}

pack_piece() {
  local piece=$1 dir=$runs/$1 pack=$packs/$1 stage
  if [[ ! -d $dir ]]; then
    echo "$piece: no run folder $dir here; its pack (if any) stays"
    return 0
  fi
  if running "$piece"; then
    echo "$piece is still training in $dir; stop it first (kill -TERM its process, wait for it to exit)" >&2
    return 1
  fi
  stage=$(stage_of "$dir")
  if [[ $stage == done ]]; then
    if is_params_pack "$pack"; then
      echo "$piece: finished, its params-only pack $pack is already there"
      return 0
    fi
    rm -rf "$pack.new"
    python bin/pack.py --workdir "$dir" --out "$pack.new" --params_only
  else
    if [[ $piece == sac_stack ]]; then
      echo "warning: sac_stack is unfinished and cannot resume without its replay: not packed; finish it here" >&2
      return 0
    fi
    if ! is_baseline "$piece" && [[ -f $dir/summary.json && $(past_stage1 "$dir") == 1 ]]; then
      echo "warning: $piece is in Stage 2: its resume pack has no replay and a resume from it is not the" \
        "uninterrupted run (docs/faults.md); finish Stage 2 in one session" >&2
    fi
    rm -rf "$pack.new"
    python bin/pack.py --workdir "$dir" --out "$pack.new"
  fi
  mkdir -p "$packs"
  replace_dir "$pack.new" "$pack"
}

final_eval_name() {  # the final_eval file name bin/evaluate.py --all_seeds writes for policy $1
  python -c 'import sys; from lfa_jax.run import evaluate; print(evaluate.final_eval_name(sys.argv[1], int(sys.argv[2]), "report"))' "$1" "$episodes"
}

report() {
  local done_pieces=() missing=() piece policy
  for piece in $pieces; do
    if finished "$piece"; then done_pieces+=("$piece"); else missing+=("$piece"); fi
  done
  if (( ${#missing[@]} )); then
    if [[ ${PARTIAL:-0} != 1 ]]; then
      echo "pieces ${missing[*]} are not finished: train them first (or PARTIAL=1 to report ${done_pieces[*]:-none})" >&2
      return 1
    fi
    echo "warning: reporting ${done_pieces[*]:-none} only; ${missing[*]} not finished" >&2
  fi
  if [[ " ${done_pieces[*]:-} " != *" joint "* ]] || (( ${#done_pieces[@]} < 2 )); then
    echo "the tables compare every row with joint: finish joint and at least one other piece, got: ${done_pieces[*]:-none}" >&2
    return 1
  fi
  for piece in "${done_pieces[@]}"; do  # the evaluations and the report read the params-only packs
    is_params_pack "$packs/$piece" || pack_piece "$piece"
    for policy in greedy $([[ $piece == joint ]] && echo sample random); do  # evaluates only the seeds its file lacks
      python bin/evaluate.py --workdir "$packs/$piece" --all_seeds --policy "$policy" --episodes "$episodes" \
        --seed_set report
    done
  done
  mkdir -p "$out"
  python bin/report.py "$packs" --out "$out" --variants "$(IFS=,; echo "${done_pieces[*]}")" \
    --returns "final_eval:$(final_eval_name greedy)" \
    --extra_rows "joint:$(final_eval_name sample)=LFA (sampled policy),joint:$(final_eval_name random)=Uniform random"
  # Which rows began from joint's Stage 1 checkpoint, read from each pack's forked_from.json.
  local note=$out/stage1_sharing.md shared_rows=()
  for piece in "${done_pieces[@]}"; do
    if [[ -f $packs/$piece/forked_from.json ]]; then shared_rows+=("$piece"); fi
  done
  {
    echo "# Stage 1 sharing"
    echo
    echo "Rows that started from joint's Stage 1 checkpoint (bin/train.py --start_from; forked_from.json in their" \
      "pack): ${shared_rows[*]:-none}. The other LFA rows ran their own Stage 1; the baselines have none." \
      "Why: docs/tables45.md."
  } > "$note.new"
  mv "$note.new" "$note"
  echo "tables in $out"
}

case $step in
  train) train ;;
  pack) for piece in $pieces; do pack_piece "$piece"; done ;;
  report) report ;;
  *) echo "usage: $0 [train|pack|report] (got step '$step')" >&2; exit 2 ;;
esac
