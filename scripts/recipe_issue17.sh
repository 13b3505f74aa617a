#!/usr/bin/env bash
# Issue 17's data and policies, rebuilt from a fresh clone: the world build, the oracle trajectories
# and their feature caches, the DAgger round from the shipped policy, policy B (session 14), the
# second DAgger round from B, policy C (session 15), the closed-loop checks of B and C (val_seen 40 as
# in sessions 14-15, then gate C3's protocol for C: new in session 19), and the sibling paths of
# session 16's language gate (last: neither B nor C trains on them). Every stage writes
# runs/recipe/STAGE.done when it has finished, so rerunning the script skips what is done and
# resumes what was cut off (every command it calls resumes its --out folder). Two processes at a
# time, one torch thread each; the SFT stages run alone, on RECIPE_SFT_THREADS torch threads
# (default 2).
#
#   bash scripts/recipe_issue17.sh            # all stages, in order
#   bash scripts/recipe_issue17.sh oracle     # up to and including the named stage
#   RECIPE_RUNS=/elsewhere/runs bash ...      # run folders elsewhere (e.g. the script runs from a
#                                             # frozen worktree while the main one is edited)
#
# Stages: world, oracle, relabel, caches, dagger1, policy_b, dagger2, policy_c, evals, siblings.
# Wall times on a 2-core AMD EPYC (AVX2, fp32) are in docs/training.md ("Rebuilding issue 17's
# runs from a fresh clone").
set -euo pipefail
SELF="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"
cd "$(dirname "$SELF")/.."

R=${RECIPE_RUNS:-runs}  # where the run folders go (git-ignored runs/ by default)
DONE=$R/recipe
mkdir -p "$DONE"
STAGES=(world oracle relabel caches dagger1 policy_b dagger2 policy_c evals siblings)
UNTIL=${1:-${STAGES[-1]}}
SFT_THREADS=${RECIPE_SFT_THREADS:-2}
if [[ $UNTIL != _round && ! " ${STAGES[*]} " =~ " ${UNTIL} " ]]; then
    echo "unknown stage '$UNTIL'; stages: ${STAGES[*]}" >&2
    exit 2
fi
CLI=(nice python -m adageovln.cli)
GFM=checkpoints/small/gfm
WORLD=$R/world_v2

run_stage() {  # run_stage NAME FUNCTION: skip a finished stage, time the others
    local name=$1
    if [[ -e $DONE/$name.done ]]; then
        echo "[recipe] $name: done before, skipped"
    else
        echo "[recipe] $name: started $(date -u +%FT%TZ)"
        local t0=$SECONDS
        "$2"
        echo "$((SECONDS - t0)) s, finished $(date -u +%FT%TZ)" > "$DONE/$name.done"
        echo "[recipe] $name: $((SECONDS - t0)) s"
    fi
    if [[ $name == "$UNTIL" ]]; then exit 0; fi
}

both() {  # both "CMD1" "CMD2": run two commands side by side, fail if either fails
    bash -c "$1" & local a=$!
    bash -c "$2" & local b=$!
    local rc=0
    wait "$a" || rc=$?
    wait "$b" || rc=$?
    return "$rc"
}

world() {
    if [[ ! -e $WORLD/config.json ]]; then
        "${CLI[@]}" world build --out "$WORLD" --train-houses 64 --val-unseen-houses 16 --r2r-train-paths 1600 \
            --r2r-val-seen-paths 64 --r2r-val-unseen-paths 160 --rxr-train-paths 320 --rxr-val-seen-paths 16 \
            --rxr-val-unseen-paths 32
    fi
}

oracle() {  # train paths 0-339 in two roots (one cache process each later), val_unseen for validation
    local c="${CLI[*]} collect-trajectories --episodes $WORLD --threads 1"
    both "$c --split train --paths 0:200 --out $R/traj_v5/train_a" \
         "$c --split train --paths 200:340 --out $R/traj_v5/train_b && $c --split val_unseen --out $R/traj_v5/val_unseen"
}

relabel() {  # STOP within 1 m (geodesic), and the route-turn / goal-distance targets of every frame
    local root
    for root in train_a train_b val_unseen; do
        local split=train
        [[ $root == val_unseen ]] && split=val_unseen
        [[ -e $R/traj_v5_rtd/$root/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_v5/$root" \
            --out "$R/traj_v5_rtd/$root" --episodes "$WORLD" --split "$split" --radius 1.0
    done
}

caches() {
    local c="${CLI[*]} cache-features --gfm $GFM --threads 1"
    both "$c --data $R/traj_v5/train_a --out $R/cache_v5_train_a && $c --data $R/traj_v5/val_unseen --out $R/cache_v5_val" \
         "$c --data $R/traj_v5/train_b --out $R/cache_v5_train_b"
}

siblings() {  # session 16: siblings of train paths 0-339 and of val_unseen, oracle trajectories, relabelled;
              # the train siblings cached (the val_unseen ones are scored on their sources' features)
    local split
    for split in train val_unseen; do
        local paths=()
        [[ $split == train ]] && paths=(--paths 0:340)
        [[ -e $WORLD/r2r/${split}_siblings ]] || "${CLI[@]}" world siblings --root "$WORLD" --split "$split" "${paths[@]}" --quiet
    done
    local c="${CLI[*]} collect-trajectories --episodes $WORLD --threads 1"
    both "$c --split train_siblings --out $R/traj_v5/train_siblings" \
         "$c --split val_unseen_siblings --out $R/traj_v5/val_unseen_siblings"
    for split in train_siblings val_unseen_siblings; do
        [[ -e $R/traj_v5_rtd/$split/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_v5/$split" \
            --out "$R/traj_v5_rtd/$split" --episodes "$WORLD" --split "$split" --radius 1.0
    done
    "${CLI[@]}" cache-features --gfm "$GFM" --data "$R/traj_v5/train_siblings" --out "$R/cache_v5_train_sib" --threads 1
}

dagger_round() {  # dagger_round POLICY NAME PATHS BETA MAX_ACTIONS SEED [EXTRA...]: collect, then relabel
    local policy=$1 name=$2 paths=$3 beta=$4 max_actions=$5 seed=$6
    shift 6
    "${CLI[@]}" collect-trajectories --episodes "$WORLD" --split train --mode dagger --policy "$policy" \
        --beta "$beta" --one-per-path --paths "$paths" --max-actions "$max_actions" --stop-radius 1.0 \
        --features "$R/cache_dagger_$name" --out "$R/traj_dagger_$name" --threads 1 --seed "$seed" "$@"
    [[ -e $R/traj_dagger_${name}_d/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_dagger_$name" \
        --out "$R/traj_dagger_${name}_d" --episodes "$WORLD" --split train --radius 1.0
}

dagger1() {  # session 14's round; the learner is the shipped policy (the float16 export of s13_ctrl)
    both "bash $SELF _round checkpoints/small s14a 160:240 0 80 14 --learner-stop-threshold inf &&
          bash $SELF _round checkpoints/small s14c 340:670 0.3 120 16" \
         "bash $SELF _round checkpoints/small s14b 240:340 0.3 120 15 &&
          bash $SELF _round checkpoints/small s14d 670:1000 0.3 120 17"
}

ORACLE_DATA=("$R/traj_v5_rtd/train_a" "$R/traj_v5_rtd/train_b")
ORACLE_CACHE=("$R/cache_v5_train_a" "$R/cache_v5_train_b")
ROUND1_DATA=("$R"/traj_dagger_s14{a,b,c,d}_d)
ROUND1_CACHE=("$R"/cache_dagger_s14{a,b,c,d})
ROUND2_DATA=("$R"/traj_dagger_s15{a,b}_d)
ROUND2_CACHE=("$R"/cache_dagger_s15{a,b})

sft() {  # sft INIT OUT DATA... -- CACHE...: session 14's continuation recipe (distance head 0.5)
    local init=$1 out=$2
    shift 2
    local data=() cache=()
    while [[ $1 != -- ]]; do data+=("$1"); shift; done
    shift
    cache=("$@")
    local resume=()
    [[ -d $out/checkpoints ]] && resume=(--resume)
    "${CLI[@]}" train --preset small --prompt-mode dialogue --window-turns 16 --num-history 4 --gfm "$GFM" \
        --init "$init" --data "${data[@]}" --cache "${cache[@]}" --threads "$SFT_THREADS" --max-steps 500 --batch 8 \
        --lr 3e-4 --class-balance 0.25 --subgoal-weight 0.5 --subgoal-target distance --save-every 25 \
        --val-every 250 --val-data "$R/traj_v5_rtd/val_unseen" --val-cache "$R/cache_v5_val" --out "$out" "${resume[@]}"
}

policy_b() {
    sft checkpoints/small "$R/s14_dist" "${ORACLE_DATA[@]}" "${ROUND1_DATA[@]}" -- "${ORACLE_CACHE[@]}" "${ROUND1_CACHE[@]}"
}

dagger2() {  # session 15's round, from B
    both "bash $SELF _round $R/s14_dist/final s15a 1000:1200 0.3 120 18" \
         "bash $SELF _round $R/s14_dist/final s15b 1200:1400 0.3 120 19"
}

policy_c() {
    sft "$R/s14_dist/final" "$R/s15_r2" "${ORACLE_DATA[@]}" "${ROUND1_DATA[@]}" "${ROUND2_DATA[@]}" \
        -- "${ORACLE_CACHE[@]}" "${ROUND1_CACHE[@]}" "${ROUND2_CACHE[@]}"
}

resumed() {  # resumed OUT: --resume when the run folder OUT was started before
    [[ -e $1/config.json ]] && echo "--resume --out $1" || echo "--out $1"
}

evals() {  # B and C on session 13's 40 val_seen episodes side by side, then C on gate C3's protocol
    local e="${CLI[*]} eval --data-dir $WORLD --no-progress"
    both "$e --checkpoint $R/s14_dist/final --split val_seen --num-episodes 40 --workers 1 --threads 1 $(resumed "$R/eval_s14_dist_vs40")" \
         "$e --checkpoint $R/s15_r2/final --split val_seen --num-episodes 40 --workers 1 --threads 1 $(resumed "$R/eval_s15_r2_vs40")"
    $e --checkpoint "$R/s15_r2/final" --split val_unseen --num-episodes 100 --episode-selection houses --workers 2 \
        $(resumed "$R/eval_s15_r2_vu100h")
}

if [[ $UNTIL == _round ]]; then  # one DAgger collection, run by dagger1 / dagger2 in a child process
    shift
    dagger_round "$@"
    exit 0
fi
for s in "${STAGES[@]}"; do run_stage "$s" "$s"; done
