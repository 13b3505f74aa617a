#!/usr/bin/env bash
# Issue 17's data and policies, rebuilt from a fresh clone: the world build, the oracle trajectories
# and their feature caches, the DAgger round from the shipped policy, policy B (session 14), the
# second DAgger round from B, policy C (session 15), the closed-loop checks of B and C (val_seen 40 as
# in sessions 14-15, then gate C3's protocol for C: new in session 19), and the sibling paths of
# session 16's language gate (neither B nor C trains on them); then sessions 24-25: the oracle
# trajectories of the other 1,260 train paths and their caches (scale, scale_caches), the k1 policy
# on all four oracle roots (k1) and its gate-C3 run (eval_k1), the DAgger round from k1
# (dagger_k1) and its two 300-step continuations with and without that round (k1_cont); session 26:
# k1's recipe run six times as long (k1_long: 2,400 steps, ~4 epochs of the 82k oracle frames) and
# its gate-C3 run (eval_k1_long); session 27: the shipped policy's recipe continued with the ends of
# turn runs weighted, against a plain continuation (turn_ends), both scored teacher-forced and in
# the closed loop on training paths and val_unseen (eval_turn_ends); the better arm driving 100
# training paths without stopping, scored on those states (nostop_probe), and 150 more steps
# with and without them (nostop_arms); session 28: nostop150 over 417 more training paths
# (nostop_round), 300 more steps on every no-STOP root with nostop150, round2 and the shipped
# policy on gate C3 (nostop_train), and the same steps with the oracle roots four times over
# (nostop_mix); session 29: mix over the train paths no policy had driven (nostop_round3), then
# 300 steps from mix on every no-STOP root with their STOP within 1 m or 2 m, and both on gate C3
# (nostop_train3); session 30: the shipped policy on gate C3 with its own and another path's
# instruction (language_c3), and 200 steps from it told the room its route enters next against
# the same steps without (next_room), both on gate C3; session 31: the shipped policy never
# stopping, plain and turning when blocked, every STOP rule scored from those runs (stop_rules);
# 150 steps from the shipped policy with its own never-stopping walks labelled by the oracle, and
# gate C3 for it (nostop_shipped); session 32: the perfect-goal-detector ceiling of those walks,
# STOP labelled where the goal landmark is in view, 150 steps from the shipped policy so (goal_view);
# session 33: a round of the shipped policy's walks turning when blocked, its vision tower pretrained on
# what the frames show, 150 steps on the round with a head told whether the frame sees the goal
# landmark from the shipped and from the pretrained-vision policy, both on gate C3 (tb_round); views of
# 400 new houses, the vision tower pretrained on them, 200 steps of SFT from it, gate C3 (vision_views);
# session 34: 600 steps from it with the tower frozen and trained, and on a world of 256 new houses (houses_v3);
# session 35: a goal-distance head trained alone on the learner's own walks, the doors probes, the tower
# pretrained on doors too and SFT from it, the SFT recipe without memory frames, gate C3 (near_doors);
# world_v4's 1,536 oracle trajectories of 512 more new houses and their caches (houses_v4);
# session 36: the explorer teacher's trajectories of world_v4's paths 0-767 and of 80 val_unseen paths,
# their look frames, 400 SFT steps on them from s34_v3w_sft600, teacher-forced, gate C3 argmax and with
# session 32's rules, its never-stopping walk; the same steps with the look frames weighted (explorer);
# session 37: the room beyond a doorway at the explorer's looks probed from two towers, a DAgger round of
# s36_x400 labelled by the explorer, 300 steps on it with and without a door_next head, teacher-forced on
# the looks, gate C3; 300 steps told the route's next room (explorer_dagger); session 38: the route's distance
# read from the instruction (path length and start-goal line) and the STOP rule at it, scored on the walks of
# sessions 34-37, a second explorer-labelled DAgger round with the teacher mixed in, the door arm's walk on
# unseen train paths, gate C3 with the rule (route_distance); session 39: a second explorer-labelled round
# with the learner alone driving, 300 steps on it, its never-stopping C3 walk (learner_round), and the door
# arm's recipe at 900 steps with its walk (door_long); session 40: the goal-room STOP rule, a here head
# trained alone on the door arm and its walk on unseen train paths, the door arm's recipe with a here head and
# with another seed, their never-stopping C3 walks scored by the STOP rules, gate C3 for the here arm's argmax and for its recipe with seed 1 (goal_room);
# session 41: a goal detector (a small CNN of its own) trained on 1,194 houses' views and the learner's DAgger
# walks, its STOP rule chosen on the door arm's val_seen walk and scored on a 500-step never-stopping C3 walk
# (goal_detector).
# Every stage writes
# runs/recipe/STAGE.done when it has finished, so rerunning the script skips what is done and
# resumes what was cut off (every command it calls resumes its --out folder). Two processes at a
# time, one torch thread each; the SFT stages run alone, on RECIPE_SFT_THREADS torch threads
# (default 2); the A/B arms of k1_cont and turn_ends run side by side on one thread each.
#
#   bash scripts/recipe_issue17.sh            # all stages, in order
#   bash scripts/recipe_issue17.sh oracle     # up to and including the named stage
#   bash scripts/recipe_issue17.sh --only world oracle relabel caches scale scale_caches k1
#                                             # just the named stages, in the order given (those
#                                             # the named ones need must be among them or done)
#   RECIPE_RUNS=/elsewhere/runs bash ...      # run folders elsewhere (e.g. the script runs from a
#                                             # frozen worktree while the main one is edited)
#
# Stages: world, oracle, relabel, caches, dagger1, policy_b, dagger2, policy_c, evals, siblings,
# scale, scale_caches, k1, eval_k1, dagger_k1, k1_cont, k1_long, eval_k1_long, turn_ends,
# eval_turn_ends, nostop_probe, nostop_arms, nostop_round, nostop_train, nostop_mix, nostop_round3,
# nostop_train3, language_c3, next_room, stop_rules, nostop_shipped, goal_view, tb_round, vision_views,
# houses_v3, near_doors, houses_v4, explorer, explorer_dagger, route_distance, learner_round, door_long, goal_room, goal_detector. Wall times on a 2-core AMD EPYC (AVX2, fp32) are in docs/training.md ("Rebuilding
# issue 17's runs from a fresh clone", and the sessions 24-29 sections).
set -euo pipefail
SELF="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"
cd "$(dirname "$SELF")/.."

R=${RECIPE_RUNS:-runs}  # where the run folders go (git-ignored runs/ by default)
DONE=$R/recipe
mkdir -p "$DONE"
STAGES=(world oracle relabel caches dagger1 policy_b dagger2 policy_c evals siblings scale scale_caches k1 eval_k1
        dagger_k1 k1_cont k1_long eval_k1_long turn_ends eval_turn_ends nostop_probe nostop_arms nostop_round
        nostop_train nostop_mix nostop_round3 nostop_train3 language_c3 next_room stop_rules nostop_shipped goal_view
        tb_round vision_views houses_v3 near_doors houses_v4 explorer explorer_dagger route_distance learner_round door_long goal_room goal_detector)
SFT_THREADS=${RECIPE_SFT_THREADS:-2}
known_stage() {
    if [[ ! " ${STAGES[*]} " =~ " $1 " ]]; then
        echo "unknown stage '$1'; stages: ${STAGES[*]}" >&2
        exit 2
    fi
}
if [[ ${1:-} == --only ]]; then  # just the named stages
    shift
    if [[ $# == 0 ]]; then echo "--only needs at least one stage; stages: ${STAGES[*]}" >&2; exit 2; fi
    for s in "$@"; do known_stage "$s"; done
    RUN=("$@")
    UNTIL=${RUN[-1]}
else
    UNTIL=${1:-${STAGES[-1]}}
    [[ $UNTIL == _* ]] || known_stage "$UNTIL"  # _round, _relabel, _cont: pieces run by a stage
    RUN=("${STAGES[@]}")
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

relabel_root() {  # relabel_root ROOT SPLIT: STOP within 1 m and the per-frame targets, into traj_v5_rtd
    [[ -e $R/traj_v5_rtd/$1/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_v5/$1" \
        --out "$R/traj_v5_rtd/$1" --episodes "$WORLD" --split "$2" --radius 1.0
}

relabel_once() {  # relabel_once SRC DST WORLD SPLIT: STOP within 1 m and the per-frame targets, unless DST exists
    [[ -e $2/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$1" --out "$2" --episodes "$3" --split "$4" \
        --radius 1.0
}

oracle() {  # train paths 0-339 in two roots (one cache process each later), val_unseen for validation
    local c="${CLI[*]} collect-trajectories --episodes $WORLD --threads 1"
    both "$c --split train --paths 0:200 --out $R/traj_v5/train_a" \
         "$c --split train --paths 200:340 --out $R/traj_v5/train_b && $c --split val_unseen --out $R/traj_v5/val_unseen"
}

relabel() {  # STOP within 1 m (geodesic), and the route-turn / goal-distance targets of every frame
    relabel_root train_a train
    relabel_root train_b train
    relabel_root val_unseen val_unseen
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
    relabel_root train_siblings train_siblings
    relabel_root val_unseen_siblings val_unseen_siblings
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

times() {  # times N WORD...: the words N times over (a root passed N times weighs N times; paths have no spaces)
    local n=$1 i words=()
    shift
    for ((i = 0; i < n; i++)); do words+=("$@"); done
    echo "${words[*]}"
}

resumed() {  # resumed OUT: --resume when the run folder OUT was started before
    [[ -e $1/config.json ]] && echo "--resume --out $1" || echo "--out $1"
}

run_resumed() {  # run_resumed OUT: --resume when the training run OUT has a checkpoint
    [[ -d $1/checkpoints ]] && echo "--resume" || true
}

evals() {  # B and C on session 13's 40 val_seen episodes side by side, then C on gate C3's protocol
    local e="${CLI[*]} eval --data-dir $WORLD --no-progress"
    both "$e --checkpoint $R/s14_dist/final --split val_seen --num-episodes 40 --workers 1 --threads 1 $(resumed "$R/eval_s14_dist_vs40")" \
         "$e --checkpoint $R/s15_r2/final --split val_seen --num-episodes 40 --workers 1 --threads 1 $(resumed "$R/eval_s15_r2_vs40")"
    $e --checkpoint "$R/s15_r2/final" --split val_unseen --num-episodes 100 --episode-selection houses --workers 2 \
        $(resumed "$R/eval_s15_r2_vu100h")
}

scale() {  # session 24: the oracle trajectories of train paths 340-969 and 970-1599, relabelled
    local c="${CLI[*]} collect-trajectories --episodes $WORLD --split train --threads 1"
    both "$c --paths 340:970 --out $R/traj_v5/train_c && bash $SELF _relabel train_c train" \
         "$c --paths 970:1600 --out $R/traj_v5/train_d && bash $SELF _relabel train_d train"
}

scale_caches() {
    local c="${CLI[*]} cache-features --gfm $GFM --threads 1"
    both "$c --data $R/traj_v5/train_c --out $R/cache_v5_train_c" "$c --data $R/traj_v5/train_d --out $R/cache_v5_train_d"
}

ALL_ORACLE_DATA=("$R"/traj_v5_rtd/train_{a,b,c,d})
ALL_ORACLE_CACHE=("$R"/cache_v5_train_{a,b,c,d})

step_hint_sft() {  # step_hint_sft INIT OUT STEPS LR THREADS DATA... -- CACHE... [-- FLAG...]: session 23's step-hint recipe
    local init=$1 out=$2 steps=$3 lr=$4 threads=$5
    shift 5
    local data=() cache=()
    while [[ $1 != -- ]]; do data+=("$1"); shift; done
    shift
    while [[ $# -gt 0 && $1 != -- ]]; do cache+=("$1"); shift; done
    [[ $# -gt 0 ]] && shift
    local resume=()
    [[ -d $out/checkpoints ]] && resume=(--resume)
    "${CLI[@]}" train --init "$init" --step-hints --data "${data[@]}" --cache "${cache[@]}" --threads "$threads" \
        --max-steps "$steps" --batch 8 --lr "$lr" --class-balance 0.25 --save-every 25 --out "$out" "${resume[@]}" "$@"
}

k1() {  # session 24's k1 arm: the shipped policy, 400 more steps on all 1,600 oracle paths, one action per turn
    step_hint_sft checkpoints/small "$R/s24_k1" 400 5e-4 "$SFT_THREADS" "${ALL_ORACLE_DATA[@]}" -- "${ALL_ORACLE_CACHE[@]}"
}

eval_k1() {  # gate C3's protocol: 100 val_unseen episodes over all 16 houses, 500 steps, no forced STOP
    "${CLI[@]}" eval --checkpoint "$R/s24_k1/final" --data-dir "$WORLD" --split val_unseen --num-episodes 100 \
        --episode-selection houses --workers 2 --threads 1 --no-progress $(resumed "$R/eval_s24_k1_vu100h")
}

dagger_k1() {  # session 25's round: k1 drives train paths 0-399 (beta 0.3), the oracle labels
    both "bash $SELF _round $R/s24_k1/final k1a 0:200 0.3 120 25" "bash $SELF _round $R/s24_k1/final k1b 200:400 0.3 120 26"
}

k1_cont() {  # session 25: 300 more steps from k1, on the oracle roots alone (ctrl) and with the round (dagger)
    both "bash $SELF _cont $R/s25_k1_ctrl ${ALL_ORACLE_DATA[*]} -- ${ALL_ORACLE_CACHE[*]}" \
         "bash $SELF _cont $R/s25_k1_dagger ${ALL_ORACLE_DATA[*]} $R/traj_dagger_k1a_d $R/traj_dagger_k1b_d -- \
              ${ALL_ORACLE_CACHE[*]} $R/cache_dagger_k1a $R/cache_dagger_k1b"
}

k1_long() {  # k1's recipe over 2,400 steps (one cosine schedule), held-out CE every 400 steps
    step_hint_sft checkpoints/small "$R/s26_k1_long" 2400 5e-4 "$SFT_THREADS" "${ALL_ORACLE_DATA[@]}" \
        -- "${ALL_ORACLE_CACHE[@]}" -- --val-every 400 --val-data "$R/traj_v5_rtd/val_unseen" --val-cache "$R/cache_v5_val"
}

eval_k1_long() {
    "${CLI[@]}" eval --checkpoint "$R/s26_k1_long/final" --data-dir "$WORLD" --split val_unseen --num-episodes 100 \
        --episode-selection houses --workers 2 --threads 1 --no-progress $(resumed "$R/eval_s26_k1_long_vu100h")
}

turn_ends() {  # session 27: the shipped policy, 300 more steps on train_a + b, plain (ctrl) and with the
               # ends of turn runs (the label changes after >= 2 turns) weighted x8 (turnend)
    [[ -e $R/traj_v5_te8/train_b/annotations.json ]] || "${CLI[@]}" mark-label-changes \
        --data "${ORACLE_DATA[@]}" --weight 8 --min-run 2 --after-turns --out "$R/traj_v5_te8"
    both "bash $SELF _arm $R/s27_ctrl ${ORACLE_DATA[*]}" "bash $SELF _arm $R/s27_turnend $R/traj_v5_te8/train_a $R/traj_v5_te8/train_b"
}

eval_turn_ends() {  # both arms and the shipped policy they start from, teacher-forced (val_unseen, train_a)
                    # and in the closed loop on 40 of their own training paths (0-339) and 40 val_unseen
                    # episodes, over the houses, 500 steps
    local arm
    for arm in turnend ctrl shipped; do
        local p=$R/s27_$arm/final
        [[ $arm == shipped ]] && p=checkpoints/small
        local v="${CLI[*]} validate-sft --policy $p --max-samples 64 --threads 1" scores=$R/s27_scores/$arm
        mkdir -p "$R/s27_scores"
        both "$v --data $R/traj_v5_rtd/val_unseen --cache $R/cache_v5_val --out ${scores}_val_unseen.json" \
             "$v --data $R/traj_v5_rtd/train_a --cache $R/cache_v5_train_a --out ${scores}_train_a.json"
        local e="${CLI[*]} eval --checkpoint $p --data-dir $WORLD --num-episodes 40 --episode-selection houses --workers 1 --threads 1 --no-progress"
        both "$e --split train --paths 0:340 $(resumed "$R/eval_s27_${arm}_train40")" \
             "$e --split val_unseen $(resumed "$R/eval_s27_${arm}_vu40")"
    done
}

nostop_collect() {  # nostop_collect POLICY NAME PATHS_A PATHS_B SEED: POLICY drives the two path ranges alone
                    # (traj_NAME_a / _b, seeds SEED and SEED + 1) and never stops, the oracle labels every
                    # state, features cached as they are computed; then relabelled to STOP within 1 m
    local policy=$1 name=$2 paths_a=$3 paths_b=$4 seed=$5
    local c="${CLI[*]} collect-trajectories --episodes $WORLD --split train --mode dagger --policy $policy \
             --beta 0 --one-per-path --max-actions 120 --stop-radius 1.0 --learner-stop-threshold inf --threads 1"
    both "$c --paths $paths_a --features $R/cache_${name}_a --out $R/traj_${name}_a --seed $seed" \
         "$c --paths $paths_b --features $R/cache_${name}_b --out $R/traj_${name}_b --seed $((seed + 1))"
    relabel_learner "$name" 1.0 d
}

relabel_learner() {  # relabel_learner NAME RADIUS SUFFIX: traj_NAME_{a,b} with STOP within RADIUS m, into
                     # traj_NAME_{a,b}_SUFFIX
    local name=$1 radius=$2 suffix=$3 r
    for r in a b; do
        [[ -e $R/traj_${name}_${r}_$suffix/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_${name}_$r" \
            --out "$R/traj_${name}_${r}_$suffix" --episodes "$WORLD" --split train --radius "$radius"
    done
}

nostop_probe() {  # session 27: ctrl drives train paths 0-99 alone and never stops; the oracle labels every
                  # state; ctrl scored teacher-forced on them (the states its own walk reaches)
    nostop_collect "$R/s27_ctrl/final" nostop 0:50 50:100 27
    mkdir -p "$R/s27_scores"
    local v="${CLI[*]} validate-sft --policy $R/s27_ctrl/final --max-samples 128 --threads 1"
    both "$v --data $R/traj_nostop_a_d --cache $R/cache_nostop_a --out $R/s27_scores/ctrl_nostop_a.json" \
         "$v --data $R/traj_nostop_b_d --cache $R/cache_nostop_b --out $R/s27_scores/ctrl_nostop_b.json"
}

nostop_arms() {  # 150 more steps from ctrl: on train_a + b alone (plain150) and with the two no-STOP roots
    both "bash $SELF _from_ctrl $R/s27_plain150 ${ORACLE_DATA[*]} -- ${ORACLE_CACHE[*]}" \
         "bash $SELF _from_ctrl $R/s27_nostop150 ${ORACLE_DATA[*]} $R/traj_nostop_a_d $R/traj_nostop_b_d \
              -- ${ORACLE_CACHE[*]} $R/cache_nostop_a $R/cache_nostop_b"
    local e="${CLI[*]} eval --data-dir $WORLD --split val_unseen --num-episodes 40 --episode-selection houses \
             --workers 1 --threads 1 --no-progress"
    both "$e --checkpoint $R/s27_plain150/final $(resumed "$R/eval_s27_plain150_vu40")" \
         "$e --checkpoint $R/s27_nostop150/final $(resumed "$R/eval_s27_nostop150_vu40")"
}

nostop_round() {  # session 28: nostop150 drives train paths NOSTOP2_A and NOSTOP2_B alone and never stops, the
                  # oracle labels (~19 s per trajectory per process, 4,030 s)
    nostop_collect "$R/s27_nostop150/final" nostop2 "$NOSTOP2_A" "$NOSTOP2_B" 29
}

NOSTOP2_A=100:309  # the train paths session 28 drove in its hour (209 + 208 trajectories); the rest of
NOSTOP2_B=850:1058  # 100-1599 is for the next round, driven by the policy this one trains
nostop_round3() {  # session 29: mix (the closer walker of the two on C3) drives train paths NOSTOP3_A and
                   # NOSTOP3_B alone and never stops, the oracle labels (~21 s per trajectory per process;
                   # 4,840 s until killed, the first 41 min beside mix's C3 run)
    nostop_collect "$R/s28_mix/final" nostop3 "$NOSTOP3_A" "$NOSTOP3_B" 31
}

NOSTOP3_A=309:464  # the train paths session 29 drove in the 80 minutes it set aside (155 + 155); the rest
NOSTOP3_B=1058:1213  # of 309-849 and 1058-1599 is for the next round
NOSTOP_DATA=("$R"/traj_nostop_{a,b}_d "$R"/traj_nostop2_{a,b}_d)
NOSTOP_CACHE=("$R"/cache_nostop_{a,b} "$R"/cache_nostop2_{a,b})
NOSTOP3_DATA=("$R"/traj_nostop{,2,3}_{a,b}_d)  # every no-STOP root after round 3: STOP within 1 m
NOSTOP3_R20=("$R"/traj_nostop{,2,3}_{a,b}_r20)  # the same with STOP within 2 m
NOSTOP3_CACHE=("$R"/cache_nostop{,2,3}_{a,b})

nostop_train() {  # session 28: 300 more steps from nostop150 on train_a + b and the four no-STOP roots (round2),
                  # beside nostop150 on gate C3's protocol; then round2 and the shipped policy on it
    local e="${CLI[*]} eval --data-dir $WORLD --split val_unseen --num-episodes 100 --episode-selection houses \
             --workers 1 --threads 1 --no-progress"
    both "bash $SELF _from $R/s27_nostop150/final $R/s28_round2 ${ORACLE_DATA[*]} ${NOSTOP_DATA[*]} -- ${ORACLE_CACHE[*]} ${NOSTOP_CACHE[*]}" \
         "$e --checkpoint $R/s27_nostop150/final $(resumed "$R/eval_s27_nostop150_vu100h")"
    both "$e --checkpoint $R/s28_round2/final $(resumed "$R/eval_s28_round2_vu100h")" \
         "$e --checkpoint checkpoints/small $(resumed "$R/eval_shipped_vu100h")"
}

nostop_mix() {  # session 28: round2's recipe with the oracle roots four times over (54% of the frames, not 22%:
                # round2 learned not to stop), then gate C3's protocol
    bash "$SELF" _from "$R/s27_nostop150/final" "$R/s28_mix" $(times 4 "${ORACLE_DATA[@]}") "${NOSTOP_DATA[@]}" \
        -- $(times 4 "${ORACLE_CACHE[@]}") "${NOSTOP_CACHE[@]}"
    "${CLI[@]}" eval --checkpoint "$R/s28_mix/final" --data-dir "$WORLD" --split val_unseen --num-episodes 100 \
        --episode-selection houses --workers 2 --threads 1 --no-progress $(resumed "$R/eval_s28_mix_vu100h")
}

nostop_train3() {  # session 29: 300 more steps from mix on the oracle roots six times over and every no-STOP root,
                   # their STOP within 1 m (s29_r10) or within 2 m (s29_r20: every such frame a success),
                   # side by side (1,686 s each); then both on gate C3's protocol, side by side
    local r
    for r in nostop nostop2 nostop3; do relabel_learner $r 2.0 r20; done
    local oracle6 cache6
    oracle6=$(times 6 "${ORACLE_DATA[@]}") cache6=$(times 6 "${ORACLE_CACHE[@]}")
    both "bash $SELF _from $R/s28_mix/final $R/s29_r10 $oracle6 ${NOSTOP3_DATA[*]} -- $cache6 ${NOSTOP3_CACHE[*]}" \
         "bash $SELF _from $R/s28_mix/final $R/s29_r20 $oracle6 ${NOSTOP3_R20[*]} -- $cache6 ${NOSTOP3_CACHE[*]}"
    local e="${CLI[*]} eval --data-dir $WORLD --split val_unseen --num-episodes 100 --episode-selection houses \
             --workers 1 --threads 1 --no-progress"
    both "$e --checkpoint $R/s29_r10/final $(resumed "$R/eval_s29_r10_vu100h")" \
         "$e --checkpoint $R/s29_r20/final $(resumed "$R/eval_s29_r20_vu100h")"
}

C3=(eval --data-dir "$WORLD" --split val_unseen --num-episodes 100 --episode-selection houses --workers 1 --threads 1
    --no-progress)  # gate C3's protocol (500 steps, no forced STOP), one worker

language_c3() {  # session 30: the shipped policy on gate C3 with its own and with another path's instruction
    both "${CLI[*]} ${C3[*]} --checkpoint checkpoints/small --instruction own $(resumed "$R/eval_s30_shipped_vu100h_own")" \
         "${CLI[*]} ${C3[*]} --checkpoint checkpoints/small --instruction other_path \
              $(resumed "$R/eval_s30_shipped_vu100h_other_path")"
}

next_room() {  # session 30: 200 steps from the shipped policy on train_a + b, each turn told the room its route
               # enters next (weight 0: shown, not taught) or not (ctrl), side by side; both on gate C3, the
               # first told the next room by the world (--room-oracle)
    both "bash $SELF _hint $R/s30_ctrl200" "bash $SELF _hint $R/s30_next200 --room-hints --room-source next --room-weight 0"
    both "${CLI[*]} ${C3[*]} --checkpoint $R/s30_ctrl200/final $(resumed "$R/eval_s30_ctrl200_vu100h")" \
         "${CLI[*]} ${C3[*]} --checkpoint $R/s30_next200/final --room-oracle $(resumed "$R/eval_s30_next200_vu100h")"
}

stop_rules() {  # session 31: the shipped policy never stopping for 200 steps on val_seen 40 and on gate C3's
                # episodes, plain and with --turn-when-blocked, and plain on 100 train paths it did not
                # train on; every STOP rule scored from those runs
                # (stop-rules; a rule none of whose episodes is `capped` is scored as on the 500-step protocol)
    local never="--checkpoint checkpoints/small --max-steps 200 --stop-threshold inf" run tb
    local seen="${CLI[*]} eval --data-dir $WORLD --split val_seen --num-episodes 40 --workers 1 --threads 1 --no-progress"
    for tb in "" _tb; do
        local flag=""
        [[ -n $tb ]] && flag=--turn-when-blocked
        both "$seen $never $flag $(resumed "$R/eval_s31_shipped_val_seen_never200$tb")" \
             "${CLI[*]} ${C3[*]} $never $flag $(resumed "$R/eval_s31_shipped_val_unseen_never200$tb")"
        for run in "$R/eval_s31_shipped_val_seen_never200$tb" "$R/eval_s31_shipped_val_unseen_never200$tb"; do
            "${CLI[@]}" stop-rules "$run" --thresholds 0.3 --out "$run.rules.json"
        done
    done
    # a larger tuning split: 100 train paths the policy did not train on (340-1599), over the houses
    local train=$R/eval_s31_shipped_train340_never200
    "${CLI[@]}" eval --data-dir "$WORLD" --split train --paths 340:1600 --num-episodes 100 --episode-selection houses \
        --workers 1 --threads 1 --no-progress $never $(resumed "$train")
    "${CLI[@]}" stop-rules "$train" --thresholds 0.3 --out "$train.rules.json"
    # the N the train paths chose (28), on gate C3's 500-step protocol
    "${CLI[@]}" "${C3[@]}" --checkpoint checkpoints/small --stop-after-forward 28 --workers 2 \
        $(resumed "$R/eval_s31_shipped_vu100h_saf28")
}

shipped150() {  # shipped150 NAME ROOT CACHE: 150 steps from the shipped policy on train_a + b and the learner
                # root ROOT (its feature cache CACHE) into $R/NAME, then gate C3 for it (eval_NAME_vu100h)
    local resume=()
    [[ -d $R/$1/checkpoints ]] && resume=(--resume)
    "${CLI[@]}" train --init checkpoints/small --data "${ORACLE_DATA[@]}" "$2" --cache "${ORACLE_CACHE[@]}" "$3" \
        --threads 1 --max-steps 150 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 --out "$R/$1" "${resume[@]}"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/$1/final" $(resumed "$R/eval_$1_vu100h")
}

nostop_shipped() {  # sessions 30-31: the shipped policy drives train paths 340-413 alone and never stops, the
                    # oracle labels (session 30 stopped the collection after these 74); relabelled to STOP
                    # within 1 m; 150 steps from the shipped policy on train_a + b and that root; gate C3,
                    # and its never-stopping walk on those episodes
    [[ -e $R/traj_nostop_s30/annotations.json ]] || "${CLI[@]}" collect-trajectories --episodes "$WORLD" --split train \
        --mode dagger --policy checkpoints/small --beta 0 --one-per-path --max-actions 120 --stop-radius 1.0 \
        --learner-stop-threshold inf --threads 1 --paths 340:414 --features "$R/cache_nostop_s30" \
        --out "$R/traj_nostop_s30" --seed 33
    [[ -e $R/traj_nostop_s30_d/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_nostop_s30" \
        --out "$R/traj_nostop_s30_d" --episodes "$WORLD" --split train --radius 1.0
    shipped150 s31_nostop150 "$R/traj_nostop_s30_d" "$R/cache_nostop_s30"
    # its never-stopping walk on the same episodes (what its P(STOP) reads there), every STOP rule scored
    local never=$R/eval_s31_nostop150_val_unseen_never200
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s31_nostop150/final" --max-steps 200 --stop-threshold inf $(resumed "$never")
    "${CLI[@]}" stop-rules "$never" --thresholds 0.3 --out "$never.rules.json"
}

goal_view() {  # session 32 (needs stop_rules and nostop_shipped): what a perfect goal detector would score on
               # session 31's never-stopping walks
               # (stop-rules --goal-view); the shipped policy's walks on train paths 414-519; STOP relabelled
               # within 3 m where the frame sees the goal landmark within 3 m (relabel-stop --in-view), and
               # 150 steps from the shipped policy with session 30's walks so labelled (s32_view150), as
               # s31_nostop150 with its 1 m labels; gate C3 for it
    local run view
    for run in val_unseen_never200 val_seen_never200 train340_never200 val_seen_never200_tb; do
        view=$R/eval_s31_shipped_$run
        "${CLI[@]}" stop-rules "$view" --min-forward 0 28 --goal-view 1.5 2 2.5 3 4 --out "$view.view.json"
    done
    [[ -e $R/traj_nostop_s32/annotations.json ]] || "${CLI[@]}" collect-trajectories --episodes "$WORLD" --split train \
        --mode dagger --policy checkpoints/small --beta 0 --one-per-path --max-actions 120 --stop-radius 1.0 \
        --learner-stop-threshold inf --threads 1 --paths 414:520 --features "$R/cache_nostop_s32" \
        --out "$R/traj_nostop_s32" --seed 34
    local name
    for name in s30 s32; do
        [[ -e $R/traj_nostop_${name}_v3/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_nostop_$name" \
            --out "$R/traj_nostop_${name}_v3" --episodes "$WORLD" --split train --radius 3.0 --in-view 3.0
        [[ -e $R/traj_nostop_${name}_r3/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_nostop_$name" \
            --out "$R/traj_nostop_${name}_r3" --episodes "$WORLD" --split train --radius 3.0
    done
    shipped150 s32_view150 "$R/traj_nostop_s30_v3" "$R/cache_nostop_s30"
    # session 31's two partial C3 walks, completed (their stages resume them), scored with the ceiling
    for view in "$R/eval_s31_nostop150_val_unseen_never200" "$R/eval_s31_shipped_val_unseen_never200_tb"; do
        "${CLI[@]}" stop-rules "$view" --min-forward 0 24 28 32 --thresholds 0.3 --goal-view 2 2.5 3 --out "$view.view.json"
    done
    # gate C3 with both decision rules of session 31 (N as the train paths chose it)
    "${CLI[@]}" "${C3[@]}" --checkpoint checkpoints/small --turn-when-blocked --stop-after-forward 28 --workers 2 \
        $(resumed "$R/eval_s32_shipped_vu100h_tb_saf28")
}

tb_round() {  # session 33: the shipped policy drives train paths 520-599 turning when blocked and never
              # stopping (two processes), the oracle labels, STOP relabelled within 1 m; its vision tower
              # pretrained on the oracle frames (the landmark in view, its colour, the room: vision600);
              # 150 steps on train_a + b and that root with a sub-goal head told whether each frame sees the
              # goal landmark within 3 m, from the shipped policy (s33_tbview150) and from vision600
              # (s33_vistbview150), side by side; gate C3 for both with both decision rules
    local name c="${CLI[*]} collect-trajectories --episodes $WORLD --split train --mode dagger --policy checkpoints/small \
--beta 0 --one-per-path --max-actions 120 --stop-radius 1.0 --learner-stop-threshold inf --learner-turn-when-blocked --threads 1"
    both "$c --paths 520:560 --features $R/cache_tb_s33_a --out $R/traj_tb_s33_a --seed 35" \
         "$c --paths 560:600 --features $R/cache_tb_s33_b --out $R/traj_tb_s33_b --seed 36"  # resumes a cut one
    for name in a b; do
        [[ -e $R/traj_tb_s33_${name}_d/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_tb_s33_$name" \
            --out "$R/traj_tb_s33_${name}_d" --episodes "$WORLD" --split train --radius 1.0
    done
    "${CLI[@]}" pretrain-vision --init checkpoints/small --data "${ORACLE_DATA[@]/_rtd/}" --val-data "$R/traj_v5/val_unseen" \
        --world "$WORLD" --out "$R/s33/vision600" --max-steps 600 --threads 1 $(run_resumed "$R/s33/vision600")
    local view="--subgoal-weight 0.5 --subgoal-target goal_view"
    both "bash $SELF _tb checkpoints/small $R/s33_tbview150 $view" "bash $SELF _tb $R/s33/vision600/final $R/s33_vistbview150 $view"
    local rules="--turn-when-blocked --stop-after-forward 28" run
    both "${CLI[*]} ${C3[*]} --checkpoint $R/s33_tbview150/final $rules $(resumed "$R/eval_s33_tbview150_vu100h_tb_saf28")" \
         "${CLI[*]} ${C3[*]} --checkpoint $R/s33_vistbview150/final $rules $(resumed "$R/eval_s33_vistbview150_vu100h_tb_saf28")"
    for run in tbview150 vistbview150; do
        "${CLI[@]}" stop-signal "$R/eval_s33_${run}_vu100h_tb_saf28" --out "$R/eval_s33_${run}_vu100h_tb_saf28.signal.json"
    done
}

vision_views() {  # session 33: views of 400 new houses, the shipped policy's vision tower pretrained on them
                  # (visviews600), 200 steps of session 30's ctrl200 recipe from it, gate C3 (argmax); then
                  # the same from 1,194 houses and 3,000 steps (visviews3000); ctrl200 is next_room's arm
    "${CLI[@]}" world views --out "$R/views_s33" --houses 400 --per-house 50 --quiet
    "${CLI[@]}" pretrain-vision --init checkpoints/small --data "$R/views_s33/frames" --world "$R/views_s33" \
        --val-data "$R/traj_v5/val_unseen" --val-world "$WORLD" --out "$R/s33/visviews600" --max-steps 600 --threads 2 \
        $(run_resumed "$R/s33/visviews600")
    "${CLI[@]}" train --init "$R/s33/visviews600/final" --data "${ORACLE_DATA[@]}" --cache "${ORACLE_CACHE[@]}" \
        --threads "$SFT_THREADS" --max-steps 200 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 \
        --out "$R/s33_visviews_sft200" $(run_resumed "$R/s33_visviews_sft200")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s33_visviews_sft200/final" --workers 2 $(resumed "$R/eval_s33_visviews_sft200_vu100h")
    # the same on 1,194 houses (indices 0-1199) for 3,000 steps, its probe, SFT and gate C3
    "${CLI[@]}" world views --out "$R/views_s33" --houses 1200 --per-house 50 --quiet
    "${CLI[@]}" pretrain-vision --init checkpoints/small --data "$R/views_s33/frames" --world "$R/views_s33" \
        --val-data "$R/traj_v5/val_unseen" --val-world "$WORLD" --out "$R/s33/visviews3000" --max-steps 3000 \
        --val-every 500 --save-every 250 --threads 2 $(run_resumed "$R/s33/visviews3000")
    "${CLI[@]}" probe-actions --data "$R/traj_v5/train_a" --val-data "$R/traj_v5/val_unseen" --target objects \
        --world "$WORLD" --policy "$R/s33/visviews3000/final" --readout token_mean --threads 1 \
        --out "$R/s33/probe_objects_visviews3000_tm.json"
    "${CLI[@]}" train --init "$R/s33/visviews3000/final" --data "${ORACLE_DATA[@]}" --cache "${ORACLE_CACHE[@]}" \
        --threads "$SFT_THREADS" --max-steps 200 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 \
        --out "$R/s33_visviews3000_sft200" $(run_resumed "$R/s33_visviews3000_sft200")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s33_visviews3000_sft200/final" --workers 2 \
        $(resumed "$R/eval_s33_visviews3000_sft200_vu100h")
}

houses_v3() {  # session 34: ctrl200's recipe from visviews3000 for 600 steps on train_a + b, with the vision
               # tower frozen (s34_vv3000_fz600) and trained (s34_vv3000_sft600), side by side, gate C3 for
               # both; then world_v3 (seed 1: 256 training houses none of world_v2's), oracle trajectories of
               # its 768 paths (two roots), STOP relabelled within 1 m, their caches, and the trained-tower
               # recipe on train_a + b and both roots (s34_v3w_sft600), gate C3 with the argmax and both rules;
               # a never-stopping round of it on world_v3 and 150 steps with it (s34_v3w_nostop150)
    local v3=$R/world_v3 part c
    both "bash $SELF _v3arm $R/s34_vv3000_fz600 --freeze-vision" "bash $SELF _v3arm $R/s34_vv3000_sft600"
    both "${CLI[*]} ${C3[*]} --checkpoint $R/s34_vv3000_fz600/final $(resumed "$R/eval_s34_vv3000_fz600_vu100h")" \
         "${CLI[*]} ${C3[*]} --checkpoint $R/s34_vv3000_sft600/final $(resumed "$R/eval_s34_vv3000_sft600_vu100h")"
    new_houses "$v3" 1 256 768 v3w
    v3w_sft600 "$R/s33/visviews3000/final" "$R/s34_v3w_sft600"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s34_v3w_sft600/final" --workers 2 $(resumed "$R/eval_s34_v3w_sft600_vu100h")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s34_v3w_sft600/final" --workers 2 --turn-when-blocked --stop-after-forward 28 \
        $(resumed "$R/eval_s34_v3w_sft600_vu100h_tb_saf28")
    # s34_v3w_sft600 drives world_v3 paths 0-79 and 384-463 alone, never stopping, the oracle labels;
    # 150 steps from it on the four oracle roots and that round (s34_v3w_nostop150), gate C3 (argmax)
    c="${CLI[*]} collect-trajectories --episodes $v3 --split train --mode dagger --policy $R/s34_v3w_sft600/final --beta 0 \
--one-per-path --max-actions 120 --stop-radius 1.0 --learner-stop-threshold inf --threads 1"
    both "$c --paths 0:80 --features $R/cache_nostop_v3_a --out $R/traj_nostop_v3_a --seed 41" \
         "$c --paths 384:464 --features $R/cache_nostop_v3_b --out $R/traj_nostop_v3_b --seed 42"
    for part in a b; do
        [[ -e $R/traj_nostop_v3_${part}_d/annotations.json ]] || "${CLI[@]}" relabel-stop --data "$R/traj_nostop_v3_$part" \
            --out "$R/traj_nostop_v3_${part}_d" --episodes "$v3" --split train --radius 1.0
    done
    "${CLI[@]}" train --init "$R/s34_v3w_sft600/final" --data "${ORACLE_DATA[@]}" "$R"/traj_v3w_rtd/train_{a,b} \
        "$R"/traj_nostop_v3_{a,b}_d --cache "${ORACLE_CACHE[@]}" "$R"/cache_v3w_train_{a,b} "$R"/cache_nostop_v3_{a,b} \
        --threads "$SFT_THREADS" --max-steps 150 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 \
        --out "$R/s34_v3w_nostop150" $(run_resumed "$R/s34_v3w_nostop150")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s34_v3w_nostop150/final" --workers 2 $(resumed "$R/eval_s34_v3w_nostop150_vu100h")
}

v3w_sft600() {  # v3w_sft600 INIT OUT [train args]: s34_v3w_sft600's recipe from INIT (600 steps on train_a + b and
                # world_v3's two oracle roots)
    local init=$1 out=$2
    shift 2
    "${CLI[@]}" train --init "$init" --data "${ORACLE_DATA[@]}" "$R"/traj_v3w_rtd/train_{a,b} \
        --cache "${ORACLE_CACHE[@]}" "$R"/cache_v3w_train_{a,b} --threads "$SFT_THREADS" --max-steps 600 --batch 8 \
        --lr 5e-4 --class-balance 0.25 --save-every 25 --out "$out" $(run_resumed "$out") "$@"
}

near_doors() {  # session 35: a goal-distance head trained alone (the policy frozen) on learner walks, scored on
                # s34_v3w_sft600's walks in 80 other houses; the doors probe of the shipped and visviews3000 towers;
                # visviews3000 pretrained 1,500 more steps with doors as a fourth target (visdoors1500), its probe,
                # s34_v3w_sft600's recipe from it (s35_doors_v3w_sft600), teacher-forced and gate C3 (argmax);
                # the same recipe with no memory frames (s35_mem0_v3w_sft600)
    mkdir -p "$R/s35"
    "${CLI[@]}" train --init "$R/s34_v3w_sft600/final" --heads-only --subgoal-weight 1 --subgoal-target distance \
        --data "$R"/traj_nostop_v3_a_d "$R"/traj_tb_s33_{a,b}_d --cache "$R"/cache_nostop_v3_a "$R"/cache_tb_s33_{a,b} \
        --threads 1 --max-steps 300 --batch 8 --lr 3e-3 --save-every 100 --out "$R/s35_head_near" \
        $(run_resumed "$R/s35_head_near")
    local part policy
    for part in a b; do
        "${CLI[@]}" validate-sft --policy "$R/s35_head_near/final" --data "$R/traj_nostop_v3_${part}_d" \
            --cache "$R/cache_nostop_v3_$part" --max-samples 200 --threads 1 --out "$R/s35/val_head_near_$part.json"
    done
    local probe=(probe-actions --data "$R/traj_v5/train_a" --val-data "$R/traj_v5/val_unseen" --target doors
                 --world "$WORLD" --readout token_mean --threads 1)
    both "${CLI[*]} ${probe[*]} --policy checkpoints/small --out $R/s35/probe_doors_shipped.json" \
         "${CLI[*]} ${probe[*]} --policy $R/s33/visviews3000/final --out $R/s35/probe_doors_visviews3000.json"
    "${CLI[@]}" pretrain-vision --init "$R/s33/visviews3000/final" --data "$R/views_s33/frames" --world "$R/views_s33" \
        --val-data "$R/traj_v5/val_unseen" --val-world "$WORLD" --targets objects colors rooms doors \
        --out "$R/s35/visdoors1500" --max-steps 1500 --val-every 500 --threads 2 $(run_resumed "$R/s35/visdoors1500")
    "${CLI[@]}" "${probe[@]}" --policy "$R/s35/visdoors1500/final" --out "$R/s35/probe_doors_visdoors1500.json"
    policy=$R/s35_doors_v3w_sft600
    v3w_sft600 "$R/s35/visdoors1500/final" "$policy"
    "${CLI[@]}" validate-sft --policy "$policy/final" --data "$R/traj_v5_rtd/val_unseen" --cache "$R/cache_v5_val" \
        --max-samples 64 --threads 2 --out "$R/s35/val_s35_doors_v3w_sft600.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 $(resumed "$R/eval_s35_doors_v3w_sft600_vu100h")
    # s34_v3w_sft600's recipe with no memory frames (s35_mem0_v3w_sft600): teacher-forced on val_unseen and on
    # s34_v3w_sft600's never-stopping walks, gate C3 (argmax)
    policy=$R/s35_mem0_v3w_sft600
    v3w_sft600 "$R/s33/visviews3000/final" "$policy" --num-history 0
    "${CLI[@]}" validate-sft --policy "$policy/final" --data "$R/traj_v5_rtd/val_unseen" --cache "$R/cache_v5_val" \
        --max-samples 64 --threads 2 --out "$R/s35/val_s35_mem0_v3w_sft600.json"
    "${CLI[@]}" validate-sft --policy "$policy/final" --data "$R/traj_nostop_v3_b_d" --cache "$R/cache_nostop_v3_b" \
        --max-samples 200 --threads 2 --out "$R/s35/val_mem0_nostop_b.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 $(resumed "$R/eval_s35_mem0_v3w_sft600_vu100h")
}

houses_v4() {  # session 35 (started in session 34): world_v4 (seed 2: 512 more training houses, none of world_v2's
               # or world_v3's), the oracle trajectories of its 1,536 paths in two roots, STOP relabelled within
               # 1 m, their caches; not yet trained on
    new_houses "$R/world_v4" 2 512 1536 v4w
}

val_looks() {  # val_looks POLICY LOOKS OUT: POLICY/final teacher-forced on the windows with a look of LOOKS/val_{a,b}
               # (the 80 val_unseen explorer walks, mark-looks), into OUT_a.json and OUT_b.json
    local part
    for part in a b; do
        "${CLI[@]}" validate-sft --policy "$1/final" --data "$2/val_$part" --cache "$R/cache_x_val_$part" \
            --max-samples 128 --marked-windows-only --threads 2 --out "${3}_$part.json"
    done
}

explorer() {  # session 36: the explorer teacher (collect-trajectories --teacher explorer) on world_v4's train
              # paths 0-767 and on 80 val_unseen paths (one instruction each), STOP relabelled within 1 m, caches,
              # the frames after its looks through a doorway marked (val); 400 SFT steps from s34_v3w_sft600 on
              # the train roots alone; teacher-forced (all frames and the look frames) and gate C3 (argmax)
    mkdir -p "$R/s36"
    local c="${CLI[*]} collect-trajectories --teacher explorer --threads 1" part policy
    both "$c --episodes $R/world_v4 --split train --paths 0:384 --out $R/traj_v4x/train_a" \
         "$c --episodes $R/world_v4 --split train --paths 384:768 --out $R/traj_v4x/train_b"
    both "$c --episodes $WORLD --split val_unseen --one-per-path --paths 0:40 --out $R/traj_x_val/val_a" \
         "$c --episodes $WORLD --split val_unseen --one-per-path --paths 40:80 --out $R/traj_x_val/val_b"
    for part in a b; do
        relabel_once "$R/traj_v4x/train_$part" "$R/traj_v4x_rtd/train_$part" "$R/world_v4" train
        relabel_once "$R/traj_x_val/val_$part" "$R/traj_x_val_rtd/val_$part" "$WORLD" val_unseen
    done
    c="${CLI[*]} cache-features --gfm $GFM --threads 1"
    both "$c --data $R/traj_v4x/train_a --out $R/cache_v4x_train_a" "$c --data $R/traj_v4x/train_b --out $R/cache_v4x_train_b"
    both "$c --data $R/traj_x_val/val_a --out $R/cache_x_val_a" "$c --data $R/traj_x_val/val_b --out $R/cache_x_val_b"
    [[ -e $R/traj_x_val_looks/val_b/annotations.json ]] || "${CLI[@]}" mark-looks \
        --data "$R"/traj_x_val_rtd/val_{a,b} --episodes "$WORLD" --split val_unseen --weight 2 --out "$R/traj_x_val_looks"
    policy=$R/s36_x400
    "${CLI[@]}" train --init "$R/s34_v3w_sft600/final" --data "$R"/traj_v4x_rtd/train_{a,b} \
        --cache "$R"/cache_v4x_train_{a,b} --threads "$SFT_THREADS" --max-steps 400 --batch 8 --lr 5e-4 \
        --class-balance 0.25 --save-every 25 --out "$policy" $(run_resumed "$policy")
    for policy in "$R/s34_v3w_sft600" "$R/s36_x400"; do
        val_looks "$policy" "$R/traj_x_val_looks" "$R/s36/val_looks_$(basename "$policy")"
    done
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s36_x400/final" --workers 2 $(resumed "$R/eval_s36_x400_vu100h")
    # its walk never stopping (200 steps, turning when blocked), scored by the STOP rules; C3 with session 32's rules
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s36_x400/final" --workers 2 --max-steps 200 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s36_x400_never200_tb")
    "${CLI[@]}" stop-rules "$R/eval_s36_x400_never200_tb" --min-forward 0 28 --goal-view 2.5 3 \
        --out "$R/eval_s36_x400_never200_tb.rules.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s36_x400/final" --workers 2 --turn-when-blocked --stop-after-forward 28 \
        $(resumed "$R/eval_s36_x400_vu100h_tb_saf28")
    # the same 400 steps with the frames after each look weighted x3 (and the next one): s36_x400_looks
    [[ -e $R/traj_v4x_looks/train_b/annotations.json ]] || "${CLI[@]}" mark-looks \
        --data "$R"/traj_v4x_rtd/train_{a,b} --episodes "$R/world_v4" --split train --weight 3 --span 2 \
        --out "$R/traj_v4x_looks"
    policy=$R/s36_x400_looks
    "${CLI[@]}" train --init "$R/s34_v3w_sft600/final" --data "$R"/traj_v4x_looks/train_{a,b} \
        --cache "$R"/cache_v4x_train_{a,b} --threads "$SFT_THREADS" --max-steps 400 --batch 8 --lr 5e-4 \
        --class-balance 0.25 --save-every 25 --out "$policy" $(run_resumed "$policy")
    val_looks "$policy" "$R/traj_x_val_looks" "$R/s36/val_looks_s36_x400_looks"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 --turn-when-blocked --stop-after-forward 28 \
        $(resumed "$R/eval_s36_x400_looks_vu100h_tb_saf28")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 $(resumed "$R/eval_s36_x400_looks_vu100h")
}

explorer_round() {  # explorer_round POLICY BETA TAG PATHS_A PATHS_B SEED: POLICY drives world_v4 train paths PATHS_A
                    # and PATHS_B (two processes, seeds SEED and SEED + 1) never stopping, turning when blocked,
                    # 120 actions, the explorer labelling and driving a step with probability BETA, into
                    # traj_TAG_{a,b} (features into cache_TAG_{a,b}); STOP relabelled within 1 m into traj_TAG_{a,b}_d
    local policy=$1 beta=$2 tag=$3 part
    local c="${CLI[*]} collect-trajectories --episodes $R/world_v4 --split train --mode dagger --teacher explorer \
--policy $policy --beta $beta --one-per-path --max-actions 120 --stop-radius 1.0 --learner-stop-threshold inf \
--learner-turn-when-blocked --threads 1"
    both "$c --paths $4 --features $R/cache_${tag}_a --out $R/traj_${tag}_a --seed $6" \
         "$c --paths $5 --features $R/cache_${tag}_b --out $R/traj_${tag}_b --seed $(($6 + 1))"
    for part in a b; do
        relabel_once "$R/traj_${tag}_$part" "$R/traj_${tag}_${part}_d" "$R/world_v4" train
    done
}

round_arm() {  # round_arm TAG OUT: 300 steps from s37_xd300_door on the explorer roots, round 1 (xd) and the
               # DAgger round traj_TAG_{a,b}_d, with the door_next head, into OUT
    "${CLI[@]}" train --init "$R/s37_xd300_door/final" --data "$R"/traj_v4x_rtd2/train_{a,b} "$R"/traj_xd_{a,b}_d \
        "$R/traj_${1}_a_d" "$R/traj_${1}_b_d" --cache "$R"/cache_v4x_train_{a,b} "$R"/cache_xd_{a,b} \
        "$R/cache_${1}_a" "$R/cache_${1}_b" --threads "$SFT_THREADS" --max-steps 300 --batch 8 --lr 5e-4 \
        --class-balance 0.25 --save-every 25 --subgoal-weight 0.5 --subgoal-target door_next --out "$2" \
        $(run_resumed "$2")
}

explorer_dagger() {  # session 37: what two towers' image tokens tell of the room beyond a doorway at the explorer's
                     # looks; the explorer roots relabelled anew (they gain door_next) and the val looks marked again;
                     # s36_x400 drives 128 world_v4 train paths alone, never stopping, turning when blocked, the
                     # explorer labelling (DAgger); 300 steps from s36_x400 on the roots and the round, with and without
                     # a door_next head (side by side); both teacher-forced on the looks, gate C3 (argmax); 300 steps
                     # on the roots told the route's next room (oracle hints, never taught), teacher-forced on the looks
    mkdir -p "$R/s37"
    local probe=(probe-actions --data "$R/traj_v4x_looks/train_a" --val-data "$R/traj_x_val_looks/val_a"
                 --world "$R/world_v4" --val-world "$WORLD" --target doors --readout token_mean --marked-only --threads 1)
    both "${CLI[*]} ${probe[*]} --policy $R/s36_x400/final --out $R/s37/probe_peek_doors_s36_x400.json" \
         "${CLI[*]} ${probe[*]} --policy $R/s35/visdoors1500/final --out $R/s37/probe_peek_doors_visdoors1500.json"
    local part policy
    for part in a b; do
        relabel_once "$R/traj_v4x/train_$part" "$R/traj_v4x_rtd2/train_$part" "$R/world_v4" train
        relabel_once "$R/traj_x_val/val_$part" "$R/traj_x_val_rtd2/val_$part" "$WORLD" val_unseen
    done
    [[ -e $R/traj_x_val_looks2/val_b/annotations.json ]] || "${CLI[@]}" mark-looks \
        --data "$R"/traj_x_val_rtd2/val_{a,b} --episodes "$WORLD" --split val_unseen --weight 2 --out "$R/traj_x_val_looks2"
    explorer_round "$R/s36_x400/final" 0 xd 768:832 1152:1216 51
    both "bash $SELF _xdarm $R/s37_xd300" "bash $SELF _xdarm $R/s37_xd300_door --subgoal-weight 0.5 --subgoal-target door_next"
    for policy in s36_x400 s37_xd300 s37_xd300_door; do
        val_looks "$R/$policy" "$R/traj_x_val_looks2" "$R/s37/val_looks_$policy"
    done
    for policy in s37_xd300 s37_xd300_door; do
        "${CLI[@]}" "${C3[@]}" --checkpoint "$R/$policy/final" --workers 2 $(resumed "$R/eval_${policy}_vu100h")
    done
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s37_xd300/final" --workers 2 --turn-when-blocked \
        $(resumed "$R/eval_s37_xd300_vu100h_tb")
    # the door arm's walk never stopping (200 steps, turning when blocked), scored by the STOP rules
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s37_xd300_door/final" --workers 2 --max-steps 200 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s37_xd300_door_never200_tb")
    "${CLI[@]}" stop-rules "$R/eval_s37_xd300_door_never200_tb" --min-forward 0 10 20 28 --goal-view 2.5 3 \
        --out "$R/eval_s37_xd300_door_never200_tb.rules.json"
    "${CLI[@]}" stop-rules "$R/eval_s37_xd300_door_never200_tb" --min-forward 0 20 --thresholds 0.15 0.25 0.35 0.5
    # the same walk on 40 val_seen episodes, the rules scored there (where a rule would have to be chosen)
    "${CLI[@]}" eval --data-dir "$WORLD" --split val_seen --num-episodes 40 --episode-selection houses --threads 1 \
        --no-progress --checkpoint "$R/s37_xd300_door/final" --workers 2 --max-steps 200 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s37_xd300_door_never200_tb_vs40")
    "${CLI[@]}" stop-rules "$R/eval_s37_xd300_door_never200_tb_vs40" --min-forward 0 20 --thresholds 0.15 0.25 0.35 0.5 \
        --goal-view 2.5 --out "$R/eval_s37_xd300_door_never200_tb_vs40.rules.json"
    policy=$R/s37_x300_next
    "${CLI[@]}" train --init "$R/s36_x400/final" --data "$R"/traj_v4x_rtd2/train_{a,b} --cache "$R"/cache_v4x_train_{a,b} \
        --room-hints --room-source next --room-weight 0 --threads "$SFT_THREADS" --max-steps 300 --batch 8 --lr 5e-4 \
        --class-balance 0.25 --save-every 25 --out "$policy" $(run_resumed "$policy")
    val_looks "$policy" "$R/traj_x_val_looks2" "$R/s37/val_looks_s37_x300_next"
}

route_distance() {  # session 38: how far the route goes, read from the instruction (ridge on word counts: the
                    # reference path's length, the start-goal line), fitted on world_v2 + world_v4 train; the
                    # STOP rule at it scored on the never-stopping walks of sessions 34-37; a second DAgger
                    # round labelled by the explorer, driven by s37_xd300_door with the teacher mixed in (beta
                    # 0.25), 300 steps on it; the door arm's never-stopping walk on 100 unseen world_v4 train paths
                    # (where a rule may be chosen); gate C3 of the door arm with the path-length rule (f = 1,
                    # fixed before), and of both arms with the straight-line rule (chosen on that walk)
    mkdir -p "$R/s38"
    local target run
    for target in path displacement; do
        local file=$R/s38/route_${target:0:4}_v2v4.json
        [[ -e $file ]] || "${CLI[@]}" fit-route-distance --episodes "$WORLD" "$R/world_v4" --val-episodes "$WORLD" \
            --target "$([[ $target == path ]] && echo path_length || echo displacement)" --out "$file"
    done
    local models=("$R/s38/route_path_v2v4.json" "$R/s38/route_disp_v2v4.json")
    for run in eval_s34_v3w_never200_tb eval_s36_x400_never200_tb eval_s37_xd300_door_never200_tb \
               eval_s37_xd300_door_never200_tb_vs40; do
        "${CLI[@]}" stop-rules "$R/$run" --min-forward 0 --route-distance "${models[@]}" --route-factors 0.8 1 1.2 \
            --goal-view 2.5 --out "$R/s38/$run.route.json"
    done
    explorer_round "$R/s37_xd300_door/final" 0.25 xd2 832:896 1216:1280 61
    round_arm xd2 "$R/s38_xd2_door"
    "${CLI[@]}" eval --data-dir "$R/world_v4" --split train --paths 1408:1536 --num-episodes 100 \
        --episode-selection houses --threads 1 --no-progress --workers 2 --checkpoint "$R/s37_xd300_door/final" \
        --max-steps 200 --stop-threshold inf --turn-when-blocked $(resumed "$R/eval_s38_door_never200_tb_v4train")
    "${CLI[@]}" stop-rules "$R/eval_s38_door_never200_tb_v4train" --min-forward 0 --route-distance "${models[@]}" \
        --route-factors 0.8 1 1.2 1.5 --goal-view 2.5 --out "$R/s38/eval_s38_door_never200_tb_v4train.route.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s37_xd300_door/final" --workers 2 --turn-when-blocked --stop-threshold inf \
        --stop-at-route-distance "$R/s38/route_path_v2v4.json" $(resumed "$R/eval_s38_door_vu100h_tb_path")
    # the straight-line rule, which the train-path walk chose, on C3 for both arms
    local arm
    for arm in s37_xd300_door s38_xd2_door; do
        "${CLI[@]}" "${C3[@]}" --checkpoint "$R/$arm/final" --workers 2 --turn-when-blocked --stop-threshold inf \
            --stop-at-route-distance "$R/s38/route_disp_v2v4.json" $(resumed "$R/eval_s38_${arm#s3?_}_vu100h_tb_disp")
    done
}

learner_round() {  # session 39: a second DAgger round labelled by the explorer with the learner alone driving (beta 0,
                   # as the first round; session 38's beta 0.25 round made the walk worse), s37_xd300_door on 128
                   # new world_v4 train paths; 300 steps from it on the explorer roots, round 1 and this round (not
                   # session 38's) with the door_next head; its never-stopping C3 walk scored by the STOP rules, and
                   # gate C3 with the straight-line rule
    mkdir -p "$R/s39"
    explorer_round "$R/s37_xd300_door/final" 0 xd3 896:960 1280:1344 71
    local policy=$R/s39_xd3_door
    round_arm xd3 "$policy"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 --max-steps 200 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s39_xd3_door_never200_tb")
    "${CLI[@]}" stop-rules "$R/eval_s39_xd3_door_never200_tb" --min-forward 0 --route-distance \
        "$R/s38/route_path_v2v4.json" "$R/s38/route_disp_v2v4.json" --route-factors 0.8 1 1.2 --goal-view 2.5 \
        --goal-room 0 4 --out "$R/s39/eval_s39_xd3_door_never200_tb.route.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 --turn-when-blocked --stop-threshold inf \
        --stop-at-route-distance "$R/s38/route_disp_v2v4.json" $(resumed "$R/eval_s39_xd3_door_vu100h_tb_disp")
}

door_long() {  # session 39: the door arm's recipe (s36_x400, the explorer roots and round 1, the door_next head)
               # three times as long (900 steps), its never-stopping C3 walk scored by the STOP rules
    local policy=$R/s39_door900
    "${CLI[@]}" train --init "$R/s36_x400/final" --data "$R"/traj_v4x_rtd2/train_{a,b} "$R"/traj_xd_{a,b}_d \
        --cache "$R"/cache_v4x_train_{a,b} "$R"/cache_xd_{a,b} --threads "$SFT_THREADS" --max-steps 900 --batch 8 \
        --lr 5e-4 --class-balance 0.25 --save-every 25 --subgoal-weight 0.5 --subgoal-target door_next \
        --out "$policy" $(run_resumed "$policy")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$policy/final" --workers 2 --max-steps 200 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s39_door900_never200_tb")
    "${CLI[@]}" stop-rules "$R/eval_s39_door900_never200_tb" --min-forward 0 --route-distance \
        "$R/s38/route_path_v2v4.json" "$R/s38/route_disp_v2v4.json" --route-factors 0.8 1 1.2 --goal-view 2.5 \
        --goal-room 0 4 --out "$R/s39/eval_s39_door900_never200_tb.route.json"
}

goal_room() {  # session 40: the words that name the goal's room (the room an instruction names last); a here head
               # trained alone on s37_xd300_door (its walk unchanged) and that walk on 100 unseen world_v4 train
               # paths for 300 steps (session 40 stopped it at 28 episodes), scored with the goal-room rule; the door
               # arm's recipe with a here head instead of door_next, and with seed 1 (side by side); both
               # never-stopping C3 walks, side by side, scored by the STOP rules
    mkdir -p "$R/s40"
    local words=$R/s40/goal_room_words.json models=("$R/s38/route_path_v2v4.json" "$R/s38/route_disp_v2v4.json") run
    [[ -e $words ]] || "${CLI[@]}" goal-room-words --episodes "$WORLD" "$R/world_v4" --split train --out "$words"
    local roots=("$R"/traj_v4x_rtd2/train_{a,b} "$R"/traj_xd_{a,b}_d "$R"/traj_xd2_{a,b}_d "$R"/traj_xd3_{a,b}_d)
    local caches=("$R"/cache_v4x_train_{a,b} "$R"/cache_xd_{a,b} "$R"/cache_xd2_{a,b} "$R"/cache_xd3_{a,b})
    "${CLI[@]}" train --init "$R/s37_xd300_door/final" --heads-only --subgoal-weight 1 --subgoal-target here \
        --data "${roots[@]}" --cache "${caches[@]}" --threads "$SFT_THREADS" --max-steps 300 --batch 8 --lr 3e-3 \
        --save-every 50 --out "$R/s40_door_here" $(run_resumed "$R/s40_door_here")
    "${CLI[@]}" eval --data-dir "$R/world_v4" --split train --paths 1408:1536 --num-episodes 100 \
        --episode-selection houses --threads 1 --no-progress --workers 2 --checkpoint "$R/s40_door_here/final" \
        --max-steps 300 --stop-threshold inf --turn-when-blocked $(resumed "$R/eval_s40_here_never300_tb_v4train")
    "${CLI[@]}" stop-rules "$R/eval_s40_here_never300_tb_v4train" --min-forward 0 --goal-room 0 4 8 \
        --route-distance "$R/s38/route_disp_v2v4.json" --goal-room-words "$words" --room-calls 2 4 8 \
        --room-thresholds 0.2 0.3 0.5 --room-afters 0 0.5 --room-route "$R/s38/route_disp_v2v4.json" \
        --room-route-factor 1.5 --out "$R/s40/v4train_rules.json"
    both "bash $SELF _xdarm $R/s40_xd300_here --subgoal-weight 0.5 --subgoal-target here" \
         "bash $SELF _xdarm $R/s40_xd300_door_seed1 --subgoal-weight 0.5 --subgoal-target door_next --seed 1"
    local walk="${CLI[*]} ${C3[*]} --max-steps 200 --stop-threshold inf --turn-when-blocked"
    both "$walk --checkpoint $R/s40_xd300_here/final $(resumed "$R/eval_s40_xd300_here_never200_tb")" \
         "$walk --checkpoint $R/s40_xd300_door_seed1/final $(resumed "$R/eval_s40_xd300_door_seed1_never200_tb")"
    for run in eval_s40_xd300_here_never200_tb eval_s40_xd300_door_seed1_never200_tb; do
        "${CLI[@]}" stop-rules "$R/$run" --min-forward 0 --route-distance "${models[@]}" --route-factors 0.8 1 1.2 \
            --goal-view 2.5 --goal-room 0 4 8 --out "$R/s40/$run.route.json"
    done
    "${CLI[@]}" stop-rules "$R/eval_s40_xd300_here_never200_tb" --min-forward 0 --goal-room-words "$words" \
        --room-calls 2 4 8 --room-thresholds 0.3 0.5 --room-afters 0 0.5 --room-route "$R/s38/route_disp_v2v4.json" \
        --room-route-factor 1 --out "$R/s40/eval_s40_xd300_here_never200_tb.room.json"
    # gate C3 for the here arm: its argmax, turning when blocked; then the here arm's recipe with seed 1, the same gate
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s40_xd300_here/final" --workers 2 --turn-when-blocked \
        $(resumed "$R/eval_s40_xd300_here_vu100h_tb")
    local seed1=$R/s40_xd300_here_seed1
    "${CLI[@]}" train --init "$R/s36_x400/final" --data "$R"/traj_v4x_rtd2/train_{a,b} "$R"/traj_xd_{a,b}_d \
        --cache "$R"/cache_v4x_train_{a,b} "$R"/cache_xd_{a,b} --threads "$SFT_THREADS" --max-steps 300 --batch 8 \
        --lr 5e-4 --class-balance 0.25 --save-every 25 --subgoal-weight 0.5 --subgoal-target here --seed 1 \
        --out "$seed1" $(run_resumed "$seed1")
    "${CLI[@]}" "${C3[@]}" --checkpoint "$seed1/final" --workers 2 --turn-when-blocked \
        $(resumed "$R/eval_s40_xd300_here_seed1_vu100h_tb")
}

goal_detector() {  # session 41: a goal detector trained on world views and the learner's DAgger walks (world_v4
                   # train houses), validated on the explorer's val_unseen walks; its rule scored on the door arm's
                   # val_seen walk (where the rule is chosen) and on a 500-step never-stopping C3 walk
    mkdir -p "$R/s41"
    local detector=$R/s41/detector
    "${CLI[@]}" train-goal-detector --data "$R/views_s33/frames" "$R"/traj_xd_{a,b} "$R"/traj_xd3_{a,b} \
        --world "$R/views_s33" "$R/world_v4" --val-data "$R/traj_x_val_rtd/val_a" --val-world "$WORLD" \
        --max-steps 2500 --batch 64 --val-every 500 --save-every 100 --threads 1 --out "$detector" \
        $(run_resumed "$detector")
    local grid=(--min-forward 0 --goal-view 2.5 --goal-detector "$detector/final" --detector-thresholds 0.3 0.5 0.7 0.9
                --detector-calls 1 2 3 --detector-rooms on off --detector-route "$R/s38/route_disp_v2v4.json"
                --detector-route-factor 1.5 2)
    "${CLI[@]}" stop-rules "$R/eval_s37_xd300_door_never200_tb_vs40" "${grid[@]}" \
        --detector-probabilities "$R/s41/p_vs40.json" --out "$R/s41/rules_vs40.json"
    "${CLI[@]}" "${C3[@]}" --checkpoint "$R/s37_xd300_door/final" --workers 2 --max-steps 500 --stop-threshold inf \
        --turn-when-blocked $(resumed "$R/eval_s41_door_never500_tb")
    "${CLI[@]}" stop-rules "$R/eval_s41_door_never500_tb" "${grid[@]}" --goal-view 2.5 3 \
        --route-distance "$R/s38/route_disp_v2v4.json" --detector-probabilities "$R/s41/p_c3_500.json" \
        --out "$R/s41/rules_c3_500.json"
    # the rule chosen on val_seen, run for real: gate C3 (2 workers) and gate C2 (val_seen, 1 worker), side by side
    local rule=(--checkpoint "$R/s37_xd300_door/final" --threads 1 --no-progress --turn-when-blocked --stop-threshold inf
                --stop-at-goal-detector "$detector/final" --detector-threshold 0.5 --detector-calls 1
                --stop-at-route-distance "$R/s38/route_disp_v2v4.json" --route-distance-factor 1.5)
    both "${CLI[*]} eval --data-dir $WORLD --split val_unseen --num-episodes 100 --episode-selection houses --workers 2 \
              ${rule[*]} $(resumed "$R/eval_s41_door_detector_route15_vu100h")" \
         "${CLI[*]} eval --data-dir $WORLD --split val_seen --num-episodes 40 --episode-selection houses --workers 1 \
              ${rule[*]} $(resumed "$R/eval_s41_door_detector_route15_vs40")"
}

new_houses() {  # new_houses WORLD SEED HOUSES PATHS TAG: a world of HOUSES training houses (`world build --seed SEED`;
                # a seed other than 0 makes houses none of world_v2's), the oracle trajectories of its PATHS train
                # paths in two roots traj_TAG/train_{a,b}, STOP relabelled within 1 m (traj_TAG_rtd), their caches
    local world=$1 seed=$2 houses=$3 paths=$4 tag=$5 part
    local half=$((paths / 2))
    [[ -e $world/summary.json ]] || "${CLI[@]}" world build --out "$world" --seed "$seed" --train-houses "$houses" \
        --val-unseen-houses 2 --r2r-train-paths "$paths" --r2r-val-seen-paths 8 --r2r-val-unseen-paths 8 \
        --rxr-train-paths 8 --rxr-val-seen-paths 2 --rxr-val-unseen-paths 2 --quiet
    local c="${CLI[*]} collect-trajectories --episodes $world --split train --threads 1"
    both "$c --paths 0:$half --out $R/traj_$tag/train_a" "$c --paths $half:$paths --out $R/traj_$tag/train_b"
    for part in a b; do
        [[ -e $R/traj_${tag}_rtd/train_$part/annotations.json ]] || "${CLI[@]}" relabel-stop \
            --data "$R/traj_$tag/train_$part" --out "$R/traj_${tag}_rtd/train_$part" --episodes "$world" --split train \
            --radius 1.0
    done
    c="${CLI[*]} cache-features --gfm $GFM --threads 1"
    both "$c --data $R/traj_$tag/train_a --out $R/cache_${tag}_train_a" "$c --data $R/traj_$tag/train_b --out $R/cache_${tag}_train_b"
}

case ${1:-} in  # the pieces run by the stages above in a child process
    _relabel) relabel_root "$2" "$3"; exit 0 ;;
    _cont) out=$2; shift 2; step_hint_sft "$R/s24_k1/final" "$out" 300 3e-4 1 "$@"; exit 0 ;;
    _from_ctrl) out=$2; shift 2; step_hint_sft "$R/s27_ctrl/final" "$out" 150 3e-4 1 "$@"; exit 0 ;;
    _from) init=$2 out=$3; shift 3; step_hint_sft "$init" "$out" 300 3e-4 1 "$@"; exit 0 ;;
    _arm) out=$2; shift 2; step_hint_sft checkpoints/small "$out" 300 5e-4 1 "$@" -- "${ORACLE_CACHE[@]}"; exit 0 ;;
    _tb) init=$2 out=$3; shift 3; resume=(); [[ -d $out/checkpoints ]] && resume=(--resume)  # tb_round's arms
        "${CLI[@]}" train --init "$init" --data "${ORACLE_DATA[@]}" "$R"/traj_tb_s33_{a,b}_d \
            --cache "${ORACLE_CACHE[@]}" "$R"/cache_tb_s33_{a,b} --threads 1 --max-steps 150 --batch 8 --lr 5e-4 \
            --class-balance 0.25 --save-every 25 --out "$out" "${resume[@]}" "$@"
        exit 0 ;;
    _v3arm) out=$2; shift 2  # houses_v3's arms on train_a + b
        "${CLI[@]}" train --init "$R/s33/visviews3000/final" --data "${ORACLE_DATA[@]}" --cache "${ORACLE_CACHE[@]}" \
            --threads 1 --max-steps 600 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 --out "$out" \
            $(run_resumed "$out") "$@"
        exit 0 ;;
    _xdarm) out=$2; shift 2  # explorer_dagger's arms: the explorer roots and the DAgger round, from s36_x400
        "${CLI[@]}" train --init "$R/s36_x400/final" --data "$R"/traj_v4x_rtd2/train_{a,b} "$R"/traj_xd_{a,b}_d \
            --cache "$R"/cache_v4x_train_{a,b} "$R"/cache_xd_{a,b} --threads 1 --max-steps 300 --batch 8 --lr 5e-4 \
            --class-balance 0.25 --save-every 25 --out "$out" $(run_resumed "$out") "$@"
        exit 0 ;;
    _hint) out=$2; shift 2; resume=(); [[ -d $out/checkpoints ]] && resume=(--resume)
        "${CLI[@]}" train --init checkpoints/small --data "${ORACLE_DATA[@]}" --cache "${ORACLE_CACHE[@]}" --threads 1 \
            --max-steps 200 --batch 8 --lr 5e-4 --class-balance 0.25 --save-every 25 --out "$out" "${resume[@]}" "$@"
        exit 0 ;;
esac
if [[ $UNTIL == _round ]]; then  # one DAgger collection, run by dagger1 / dagger2 / dagger_k1 in a child process
    shift
    dagger_round "$@"
    exit 0
fi
for s in "${RUN[@]}"; do run_stage "$s" "$s"; done
