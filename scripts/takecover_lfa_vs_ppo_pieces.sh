#!/bin/bash
# LFA (joint) against ppo_stack on Take Cover at equal agent steps, 5 seeds each, trained one seed at a
# time so that every piece fits a session of a 2-core machine, then joined for the evaluation and report.
#
#   bash scripts/takecover_lfa_vs_ppo_pieces.sh train joint 0       # LFA seed 0: Stage 2 from its packed Stage 1
#   bash scripts/takecover_lfa_vs_ppo_pieces.sh train ppo_stack 0   # ppo_stack seed 0, from scratch
#   bash scripts/takecover_lfa_vs_ppo_pieces.sh pack ppo_stack 0    # an unfinished piece, stopped, to commit
#   bash scripts/takecover_lfa_vs_ppo_pieces.sh report              # once all ten pieces are done
#
# `train` trains one seed of one variant in $RUNS/s<seed> (resumable: run it again after a stop) and, when
# it finishes, packs its final params to $OUT/final/<variant>/s<seed>, the folder to commit, and evaluates
# them there on 100 dev-seed episodes (greedy; for LFA also sampled and uniformly random). LFA's pieces
# start from $OUT/pieces/s<seed>: the five seeds' lockstep Stage 1, cut into one workdir per seed at its
# end with bin/split.py and packed without replay (the random frames are collected again on resume and
# checked against the piece's saved sha256). A ppo_stack piece that cannot finish in a session is stopped
# (SIGTERM saves a checkpoint) and `pack`ed to $OUT/pieces/s<seed>/ppo_stack, which `train` then resumes from
# on any machine; PPO keeps no replay, so nothing is lost. LFA's Stage 2 cannot be carried that way (its
# replay would restart empty): finish an LFA piece in the session that starts it. `report` merges each variant's pieces (bin/merge.py, which
# carries the pieces' evaluations; any seed without one is evaluated then) and writes the paired statistics
# and curves to $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-results/takecover/vs_ppo_stack}
runs=${RUNS:-runs/tc_pieces}
steps=${STEPS:-50000}
seeds="0 42 123 456 789"
case ${1:-} in
  train)
    variant=${2:?variant: joint or ppo_stack}
    seed=${3:?seed}
    mkdir -p "$runs"
    if [[ ! -d $runs/s$seed/$variant && -d $out/pieces/s$seed/$variant ]]; then
      mkdir -p "$runs/s$seed"
      cp -r "$out/pieces/s$seed/$variant" "$runs/s$seed/$variant"
    elif [[ $variant == joint && ! -d $runs/s$seed/joint ]]; then
      echo "no LFA piece $out/pieces/s$seed/joint to start Stage 2 from (results/ARCHIVE.md names the commit that holds it)" >&2
      exit 1
    fi
    python bin/ablate.py --config configs/experiment.py:takecover,cpu --variants "$variant" --seeds "$seed" \
      --workdir "$runs/s$seed" --noprogress --config.train.total_steps="$steps" \
      --config.eval.every=$((steps / 10)) --config.log.pretrain_checkpoint_every=100
    final=$out/final/$variant/s$seed
    if [[ ! -d $final ]]; then
      python bin/pack.py --workdir "$runs/s$seed/$variant" --out "$final" --params_only
    fi
    # The piece's 100-episode evaluations, in the session that trained it; merge carries them to the report.
    policies="greedy"
    if [[ $variant == joint ]]; then policies="greedy sample random"; fi
    for policy in $policies; do
      python bin/evaluate.py --workdir "$final" --all_seeds --policy "$policy" --episodes 100
    done
    ;;
  pack)
    variant=${2:?variant: ppo_stack}
    seed=${3:?seed}
    if [[ $variant != ppo_stack ]]; then
      echo "only a ppo_stack piece can be carried unfinished (LFA's Stage 2 needs its replay)" >&2
      exit 2
    fi
    if pgrep -f -- "--workdir $runs/s$seed " > /dev/null; then
      echo "the piece in $runs/s$seed is still training; stop it first (kill -TERM, then wait for it to exit)" >&2
      exit 1
    fi
    rm -rf "$out/pieces/s$seed/$variant.new"
    python bin/pack.py --workdir "$runs/s$seed/$variant" --out "$out/pieces/s$seed/$variant.new"
    rm -rf "$out/pieces/s$seed/$variant"
    mv "$out/pieces/s$seed/$variant.new" "$out/pieces/s$seed/$variant"
    ;;
  report)
    merged=$runs/merged
    for variant in joint ppo_stack; do
      if [[ ! -d $merged/$variant ]]; then
        python bin/merge.py --out "$merged/$variant" $(for s in $seeds; do echo "$out/final/$variant/s$s"; done)
      fi
      python bin/evaluate.py --workdir "$merged/$variant" --all_seeds --policy greedy --episodes 100
    done
    python bin/evaluate.py --workdir "$merged/joint" --all_seeds --policy sample --episodes 100
    python bin/evaluate.py --workdir "$merged/joint" --all_seeds --policy random --episodes 100
    python bin/report.py "$merged" --out "$out" --returns final_eval:greedy_100_dev \
      --extra_rows "joint:sample_100_dev=LFA (sampled policy),joint:random_100_dev=Uniform random"
    mkdir -p "$out/final_eval"
    for variant in joint ppo_stack; do cp -r "$merged/$variant/final_eval" "$out/final_eval/$variant"; done
    ;;
  *)
    echo "usage: $0 train joint|ppo_stack SEED | pack ppo_stack SEED | report" >&2
    exit 2
    ;;
esac
