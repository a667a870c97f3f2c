# Shell functions shared by the scripts that run, pack and resume long runs (headline.sh, tables45.sh).
# Sourced, not run: `source "$(dirname "$0")/lib/runs.sh"`. A run folder is a bin/train.py workdir; a pack
# is what bin/pack.py writes (a resume pack has checkpoints/, a params-only pack has none).

stage_of() {  # the stage in a run folder's summary.json ('done' when finished), or nothing
  [[ -f $1/summary.json ]] || return 0
  python -c 'import json, sys; print(json.load(open(sys.argv[1])).get("stage", ""))' "$1/summary.json"
}

past_stage1() {  # whether a run folder's LFA run has begun Stage 2's rollouts (env steps past Stage 1's)
  python -c 'import json, sys
s, c = (json.load(open(f"{sys.argv[1]}/{n}.json")) for n in ("summary", "config"))
print(int(s.get("stage") in ("joint", "done") and s["env_steps"] > c["train"]["pretrain_steps"]))' "$1"
}

at_stage1_end() {  # whether a run folder's LFA run stands at the end of Stage 1 (stopped there)
  [[ -f $1/summary.json && $(stage_of "$1") == joint && $(past_stage1 "$1") == 0 ]]
}

latest_checkpoint() {  # the newest finished checkpoint number of a run folder
  ls "$1/checkpoints" | grep -E '^[0-9]+$' | sort -n | tail -1
}

is_params_pack() {  # a params-only pack of a finished run: run files, no checkpoints/
  [[ -f $1/seeds.json && ! -d $1/checkpoints ]]
}

replace_dir() {  # move $1 onto $2, keeping the old $2 until the new one is in place
  if [[ -e $2 ]]; then mv "$2" "$2.old"; fi
  mv "$1" "$2"
  rm -rf "$2.old"
}

bring_in() {  # bring_in NAME DIR PACK: prints 'finished' when run NAME needs no training; on a new machine
  # (DIR absent) a resume pack PACK is copied to DIR first. Messages go to stderr.
  local name=$1 dir=$2 pack=$3
  if [[ ! -d $dir ]] && is_params_pack "$pack"; then
    echo "$name: finished (params-only pack $pack)" >&2
    echo finished
    return 0
  fi
  if [[ ! -d $dir && -d $pack/checkpoints ]]; then
    echo "$name: resuming from the resume pack $pack" >&2
    mkdir -p "$(dirname "$dir")"
    cp -r "$pack" "$dir.copy"
    mv "$dir.copy" "$dir"
  fi
  if [[ $(stage_of "$dir") == done ]]; then
    echo "$name: finished ($dir)" >&2
    echo finished
  fi
}
