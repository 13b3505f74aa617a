"""Training commands: geometry pretraining, SFT, the feature cache, held-out validation, the action probe, export."""

from __future__ import annotations

import argparse
from pathlib import Path

from adageovln.cli.common import Command, add_threads, parse_size, set_threads
from adageovln.compute import DTYPE_CHOICES
from adageovln.constants import FUSION_DEPTHS, MATCH_NEGATIVES, SUBGOAL_FIELDS, TEXT_LAYER_PATTERNS, TURN_STYLES


def _recipe(args: argparse.Namespace, preset, name: str):
    """The run's config: `--config` (strict JSON of the dataclass) or the named `--preset`."""
    if not args.config:
        return preset(args.preset)
    from adageovln.config import load_config
    from adageovln.training.pretrain_geometry import GeometryPretrainConfig
    from adageovln.training.sft import SFTConfig

    return load_config({"GeometryPretrainConfig": GeometryPretrainConfig, "SFTConfig": SFTConfig}[name], args.config)


def _pretrain_geometry_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help="recipe preset: small (the shipped GFM) or tiny")
    parser.add_argument("--config", help="a GeometryPretrainConfig JSON (strict; e.g. a run's recipe.json) instead of --preset")
    parser.add_argument("--data", required=True, help="trajectory root with depth + cameras (collect-trajectories --geometry)")
    parser.add_argument("--val-data", help="held-out trajectory root for AbsRel / delta<1.25 (e.g. world val_unseen)")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", help="start from this GFM folder instead of a random init")
    _loop_args(parser, batch_help="global batch (clips per optimizer step)", val_help="validate every N steps (with --val-data)")


def _loop_args(parser: argparse.ArgumentParser, batch_help: str, val_help: str) -> None:
    """The loop / optimiser flags shared by `pretrain-geometry` and `train` (applied by `_override_loop`)."""
    parser.add_argument("--max-steps", type=int, help="steps of the run and of its cosine learning-rate schedule")
    parser.add_argument("--end-at", type=int, metavar="STEP",
                        help="end after this step with a checkpoint there, on the --max-steps schedule (a truncated "
                             "cosine); the result is {out}/checkpoints/step_N/model, and --resume with a later --end-at goes on")
    parser.add_argument("--batch", type=int, help=batch_help)
    parser.add_argument("--grad-accum", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--save-every", type=int)
    parser.add_argument("--val-every", type=int, help=val_help)
    parser.add_argument("--seed", type=int)
    add_threads(parser, help="torch intra-op threads (default: torch's)")


def _override_loop(args: argparse.Namespace, config) -> None:
    """Apply the loop / optimiser flags shared by `pretrain-geometry` and `train` to a recipe."""
    for flag, target, name in (("max_steps", config.loop, "max_steps"), ("batch", config.loop, "global_batch"),
                               ("grad_accum", config.loop, "grad_accum"), ("save_every", config.loop, "save_every"),
                               ("val_every", config.loop, "val_every"), ("seed", config.loop, "seed"), ("lr", config.optim, "lr")):
        if getattr(args, flag) is not None:
            setattr(target, name, getattr(args, flag))


def _pretrain_geometry_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.pretrain_geometry import geometry_preset, pretrain_geometry

    set_threads(args)
    config = _recipe(args, geometry_preset, "GeometryPretrainConfig")
    config.data, config.val_data, config.init = args.data, args.val_data, args.init
    _override_loop(args, config)
    ctx = init_distributed()
    try:
        pretrain_geometry(config, args.out, resume=args.resume, ctx=ctx, end_at=args.end_at,
                          log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    return 0


def _pretrain_vision_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.training.pretrain_vision import DEFAULT_VISION_TARGETS, VISION_TARGETS

    parser.add_argument("--init", required=True, help="the policy checkpoint whose vision tower is trained "
                                                      "(e.g. checkpoints/small)")
    parser.add_argument("--data", required=True, nargs="+", help="built-in world trajectory root(s) (collect-trajectories)")
    parser.add_argument("--val-data", help="held-out trajectory root (e.g. world val_unseen) for the balanced accuracies")
    parser.add_argument("--world", required=True, help="the world build (adageovln world build --out, or world views "
                                                       "--out) whose houses label the --data frames")
    parser.add_argument("--val-world", help="the world build whose houses label --val-data (default: --world)")
    parser.add_argument("--targets", nargs="+", choices=VISION_TARGETS, default=list(DEFAULT_VISION_TARGETS),
                        help="what each frame is labelled with: the nearest landmark in view, its colour, the room, "
                             "the room the nearest doorway in view opens into (default: the first three)")
    parser.add_argument("--view-m", type=float, default=3.0, help="how far a landmark in view may stand (m)")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    _loop_args(parser, batch_help="global batch (frames per optimizer step)",
               val_help="validate every N steps (with --val-data)")


def _pretrain_vision_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.pretrain_vision import VisionPretrainConfig, pretrain_vision

    set_threads(args)
    config = VisionPretrainConfig(init=args.init, data=list(args.data), val_data=args.val_data, world=args.world,
                                  val_world=args.val_world, targets=tuple(args.targets), view_m=args.view_m)
    _override_loop(args, config)
    ctx = init_distributed()
    try:
        _, result = pretrain_vision(config, args.out, resume=args.resume, ctx=ctx, end_at=args.end_at,
                                    log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    if ctx.is_main and result.writes_final:
        print(f"{args.out}/final: the policy with its pretrained vision tower (train --init it)")
    return 0


def _goal_detector_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, nargs="+", help="built-in world trajectory roots (world views --out "
                                                                 "DIR/frames, collect-trajectories)")
    parser.add_argument("--world", required=True, nargs="+", help="the world builds whose scenes/ hold the --data houses")
    parser.add_argument("--val-data", nargs="+", default=[], help="held-out trajectory roots (other houses) for AUC, "
                                                                  "precision and recall")
    parser.add_argument("--val-world", nargs="+", default=[], help="the builds of --val-data's houses (default: --world)")
    parser.add_argument("--view-m", type=float, default=2.5, help="how near a landmark in view counts as seen (m)")
    parser.add_argument("--image-size", type=int, default=112, help="the side frames are resized to")
    parser.add_argument("--positive-weight", type=float, default=4.0, help="weight of a positive label in the BCE")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    _loop_args(parser, batch_help="global batch (frames per optimizer step)",
               val_help="validate every N steps (with --val-data)")


def _goal_detector_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.goal_detector_fit import GoalDetectorFitConfig, fit_goal_detector, world_detector_config

    set_threads(args)
    config = GoalDetectorFitConfig(data=list(args.data), world=list(args.world), val_data=list(args.val_data),
                                   val_world=list(args.val_world), positive_weight=args.positive_weight,
                                   detector=world_detector_config(image_size=args.image_size, view_m=args.view_m))
    _override_loop(args, config)
    ctx = init_distributed()
    try:
        _, result = fit_goal_detector(config, args.out, resume=args.resume, ctx=ctx,
                                      log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    if ctx.is_main and result.writes_final:
        print(f"{args.out}/final: the goal detector (eval --stop-at-goal-detector it)")
    return 0


def _action_repeat(text: str) -> tuple[str, int]:
    name, _, count = text.partition("=")
    if not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"--repeat takes ACTION=N with N >= 1 (e.g. STOP=8), got {text!r}")
    return name, int(count)


def _train_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help="recipe preset: small (the shipped policy), tiny, full (GPUs)")
    parser.add_argument("--config", help="an SFTConfig JSON (strict; e.g. a run's recipe.json) instead of --preset")
    parser.add_argument("--data", required=True, nargs="+",
                        help="trajectory root(s) (annotations.json + images/), trained on together, e.g. oracle + DAgger")
    parser.add_argument("--max-trajectories", type=int, help="train on the first N trajectories of each --data root only")
    parser.add_argument("--cache", nargs="+",
                        help="GFM feature cache of each --data root (cache-features), in the same order; without it features are streamed")
    parser.add_argument("--gfm", help="frozen GFM folder (pretrain-geometry's final/); default: the preset's random GFM")
    parser.add_argument("--mapping", help="fusion mapping: hierarchical, none, single_deep, deep_x3")
    parser.add_argument("--text-layers", choices=list(TEXT_LAYER_PATTERNS),
                        help="decoder layer pattern of a policy built from scratch: hybrid (Qwen3.5's Gated-DeltaNet ×3 + "
                        "full attention; default), or a control: full_attention (every layer softmax attention), "
                        "linear_first (Gated-DeltaNet, then 3 full) or alternating (Gated-DeltaNet, full, ...)")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", help="start from this policy checkpoint folder")
    parser.add_argument("--vlm-path", help="local Qwen3.5 folder (full preset)")
    parser.add_argument("--num-history", type=int, help="history frames per prompt, memory frames per dialogue window "
                        "(processor num_history; also applied to an --init policy: 0 re-prefills a window with the "
                        "instruction alone)")
    parser.add_argument("--prompt-mode", choices=["per_step", "dialogue"],
                        help="per_step: a whole prompt per step (JanusVLN); dialogue: windows of turns, every action "
                        "supervised (processor prompt_mode)")
    parser.add_argument("--window-turns", type=int, help="turns per dialogue window (processor window_turns; also "
                        "applied to an --init policy)")
    parser.add_argument("--actions-per-call", type=int, metavar="K",
                        help="k actions answered per VLM call (processor actions_per_call; StreamVLN 4): a dialogue "
                        "turn shows every k-th frame, the frames between stream through the GFM only; also applied "
                        "to an --init policy")
    parser.add_argument("--turn-style", choices=list(TURN_STYLES),
                        help="how a dialogue turn is wrapped (processor turn_style, from scratch): chat (a user message "
                        "and an assistant answer; default) or compact (no chat headers, ~1/3 fewer tokens per turn)")
    parser.add_argument("--answer-history", choices=["shown", "hidden"],
                        help="what earlier turns of a dialogue window show as their answer: the actions chosen, or "
                        "<|im_end|> alone (processor answer_history; also applied to an --init policy)")
    parser.add_argument("--freeze-vision", action="store_true", help="keep the VLM vision tower frozen (JanusVLN)")
    parser.add_argument("--heads-only", action="store_true",
                        help="train the sub-goal / match heads alone (needs --subgoal-weight or --match-weight > 0): "
                        "the policy's actions stay exactly its --init's, e.g. a goal-distance head fitted on the "
                        "learner's own walks and read as a STOP rule")
    parser.add_argument("--dtype", choices=DTYPE_CHOICES,
                        help="compute dtype: fp32, bf16 (autocast) or auto (bf16 only where the device computes it "
                        "natively: CUDA with bf16, a CPU with AMX / AVX512-BF16); default: the preset's (loop.dtype)")
    parser.add_argument("--bf16", action="store_const", const="bf16", dest="dtype", help="deprecated alias of --dtype bf16")
    parser.add_argument("--class-balance", type=float,
                        help="loss weight exponent p: weight (1/freq)^p of each sample's first action (0 plain, 1 balanced)")
    parser.add_argument("--subgoal-weight", type=float,
                        help="weight of the auxiliary sub-goal loss: a head predicts, at every turn, where the route goes "
                        "next (--subgoal-target; needs trajectories with its per-frame field; default 0: none)")
    parser.add_argument("--subgoal-target", choices=sorted(SUBGOAL_FIELDS),
                        help="what the sub-goal head predicts: rooms (the room the route enters next, subgoal_rooms; "
                        "room_words: the same, scored by the language-model head's logits of the room names) or "
                        "turns (the turns still needed to face the route 1 m ahead, route_turns) or distance (the "
                        "geodesic distance to the goal in bins, goal_distance_bins) or here (the room the agent "
                        "stands in, here_rooms) or goal_view (whether the frame sees the instruction's goal landmark "
                        "within 3 m, goal_in_view) or door_next (whether the doorway in view within 3 m opens into the "
                        "route's next room type, door_next; relabel-stop writes it); default rooms")
    parser.add_argument("--room-hints", action="store_true",
                        help="every turn's query names the room the agent stands in (' You are in the kitchen.'; needs "
                             "per-frame here_rooms, which relabel-stop writes): the room word becomes a token the "
                             "instruction's words can be matched with; the policy learns to say it (--room-weight)")
    parser.add_argument("--room-source", choices=("here", "next"),
                        help="which room the --room-hints name: here (the room the agent stands in, default) or next "
                             "(the room its route enters next, per-frame subgoal_rooms; ' Next: the kitchen.'): with "
                             "--room-weight 0 and eval --room-oracle, the instruction's rooms read perfectly")
    parser.add_argument("--step-hints", action="store_true",
                        help="every turn's query ends with its frame's index in the episode (' Step 17.'), so a "
                             "window knows how far the agent has come (new policies and --init alike)")
    parser.add_argument("--room-weight", type=float,
                        help="weight of each turn's room name as a target (default 1; 0 shows the true room without "
                             "teaching it: an oracle's hints)")
    parser.add_argument("--weighted-windows-only", action="store_true",
                        help="from trajectories with frame_weights (mark-partings), train only on the windows holding "
                             "a frame weighted other than 1 (around a parting); others keep every window")
    parser.add_argument("--match-weight", type=float,
                        help="weight of the instruction-match loss: a share of the windows is shown again with another "
                             "path's instruction (actions unsupervised) and a head tells own from other at every scored "
                             "turn (default 0: none)")
    parser.add_argument("--match-fraction", type=float,
                        help="share of the samples that get a copy with another instruction (default 0.5)")
    parser.add_argument("--match-negatives", choices=MATCH_NEGATIVES,
                        help="where the other instruction comes from: the path's sibling (its trajectories among the "
                             "--data roots; turns scored from --match-delay frames after the parting), another path of "
                             "the same house (every turn), or both: the sibling where there is one (default both)")
    parser.add_argument("--match-delay", type=int,
                        help="frames after a sibling parting before a turn is scored (default 4)")
    parser.add_argument("--data-weights", nargs="+", type=int, metavar="N",
                        help="how many times each --data root's samples enter an epoch, one integer >= 1 per root "
                             "(default 1 each): weighs a root without loading it twice")
    parser.add_argument("--repeat", nargs="+", metavar="ACTION=N", type=_action_repeat,
                        help="oversample: each sample whose first action is ACTION enters an epoch N times, e.g. STOP=8")
    parser.add_argument("--sharding", choices=("none", "fsdp"), default="none", help="multi-process: DDP (none) or FSDP2")
    _loop_args(parser, batch_help="global batch (samples per optimizer step, all processes)",
               val_help="validate every N steps (with --val-data and/or --val-episodes)")
    parser.add_argument("--val-episodes", help="built-in world dataset root (adageovln world build) for validation")
    parser.add_argument("--val-split", default="val_unseen")
    parser.add_argument("--val-num", type=int, default=4, help="episodes per validation")
    parser.add_argument("--val-data", help="held-out trajectory root: teacher-forced loss and accuracy every --val-every steps")
    parser.add_argument("--val-cache", help="feature cache of --val-data")


def _train_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.sft import sft_preset, train_policy
    from adageovln.training.validation import sft_validator

    set_threads(args)
    config = _recipe(args, sft_preset, "SFTConfig")
    config.data = args.data[0] if len(args.data) == 1 else args.data
    config.cache = args.cache[0] if args.cache and len(args.cache) == 1 else args.cache
    config.init = args.init
    config.max_trajectories = args.max_trajectories
    config.gfm = args.gfm if args.gfm is not None else config.gfm
    config.vlm_path = args.vlm_path or config.vlm_path
    if args.mapping:
        config.mapping = args.mapping
    if args.text_layers:
        config.text_layers = args.text_layers
    for flag, key in ((args.prompt_mode, "prompt_mode"), (args.turn_style, "turn_style")):
        if flag is not None:
            config.processor = {**config.processor, key: flag}
    for flag, key in ((args.answer_history, "answer_history"), (args.actions_per_call, "actions_per_call"),
                      (args.window_turns, "window_turns"), (args.num_history, "num_history")):
        if flag is not None:
            config.processor = {**config.processor, key: flag}
            config.init_processor = {**config.init_processor, key: flag}
    config.freeze_vision = config.freeze_vision or args.freeze_vision
    config.heads_only = config.heads_only or args.heads_only
    if args.dtype is not None:
        config.loop.dtype = args.dtype
    _override_loop(args, config)
    if args.class_balance is not None:
        config.class_balance = args.class_balance
    if args.repeat:
        config.repeat = dict(args.repeat)
    if args.data_weights:
        config.data_weights = list(args.data_weights)
    config.weighted_windows_only = config.weighted_windows_only or args.weighted_windows_only
    if args.subgoal_weight is not None:
        config.subgoal_weight = args.subgoal_weight
    config.room_hints = config.room_hints or args.room_hints
    config.step_hints = config.step_hints or args.step_hints
    if args.room_weight is not None:
        config.room_weight = args.room_weight
    if args.room_source is not None:
        config.room_source = args.room_source
    if args.subgoal_target is not None:
        config.subgoal_target = args.subgoal_target
    for flag, key in ((args.match_weight, "match_weight"), (args.match_fraction, "match_fraction"),
                      (args.match_negatives, "match_negatives"), (args.match_delay, "match_delay")):
        if flag is not None:
            setattr(config, key, flag)
    validator = sft_validator(args.val_data, args.val_cache, args.val_episodes, args.val_split, args.val_num)
    ctx = init_distributed(args.sharding)
    try:
        train_policy(config, args.out, resume=args.resume, ctx=ctx, validator=validator, end_at=args.end_at,
                     log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    return 0


def _cache_args(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--gfm", help="GFM folder (pretrain-geometry's final/)")
    source.add_argument("--policy", help="policy checkpoint whose GFM to use")
    parser.add_argument("--data", required=True, help="trajectory root")
    parser.add_argument("--out", required=True, help="cache folder (resumable)")
    parser.add_argument("--depths", type=int, nargs="+", default=list(FUSION_DEPTHS))
    parser.add_argument("--image-size", type=parse_size, default=(112, 112), help="GFM input WIDTHxHEIGHT (processor gfm_image_size)")
    parser.add_argument("--retention", default="full", help="retention policy the stream runs with (build_retention name)")
    parser.add_argument("--confidences", action="store_true", help="also store depth / point confidence maps")
    parser.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default="float16")
    parser.add_argument("--limit", type=int, help="cache the first N trajectories only")
    add_threads(parser)


def _cache_run(args: argparse.Namespace) -> int:
    from adageovln.data.trajectories import Trajectories
    from adageovln.training.feature_cache import FeatureCacheConfig, build_feature_cache

    set_threads(args)
    if args.gfm:
        from adageovln.geometry import VGGT

        gfm = VGGT.from_pretrained(args.gfm)
    else:
        from adageovln.policy import AdaGeoVLNPolicy

        gfm = AdaGeoVLNPolicy.from_pretrained(args.policy).gfm
    width, height = args.image_size
    config = FeatureCacheConfig(depths=tuple(args.depths), retention=args.retention, image_size=(height, width),
                                store_confidences=args.confidences, dtype=args.dtype)
    cache = build_feature_cache(gfm, Trajectories(args.data), args.out, config, limit=args.limit)
    print(f"{len(cache.index)} trajectories cached in {args.out} ({config.retention} retention)")
    return 0


def _validate_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, help="policy checkpoint folder (e.g. a run's checkpoints/step_N/model)")
    parser.add_argument("--data", required=True, help="held-out trajectory root")
    parser.add_argument("--cache", help="its GFM feature cache (needed unless the policy has no fusion)")
    parser.add_argument("--max-samples", type=int, default=256, help="step samples, spread evenly over the set")
    parser.add_argument("--spread", type=int, default=0, metavar="N",
                        help="also print the answer position's spread across N held-out prompts per decoder layer")
    parser.add_argument("--instruction-swap", type=int, default=0, metavar="N",
                        help="also score N samples per window (first 4 windows) with another trajectory's "
                             "instruction: how much the actions depend on the instruction, window by window")
    parser.add_argument("--sibling-pairs", metavar="ROOT",
                        help="also score the policy where --data's paths and their siblings (this trajectory root, "
                             "collected from a `world siblings` split) part: only the instruction tells the two apart")
    parser.add_argument("--max-pairs", type=int, default=256, help="sibling pairs to score, spread evenly")
    parser.add_argument("--match-delay", type=int, default=4,
                        help="with --sibling-pairs and a policy with an instruction-match head: score the head at the "
                             "turns this many frames past each parting and later (default 4)")
    parser.add_argument("--window-turns", type=int, metavar="N",
                        help="score a dialogue policy on windows of N turns instead of its own length (as eval --window-turns)")
    parser.add_argument("--marked-windows-only", action="store_true",
                        help="of trajectories with frame_weights (mark-label-changes, mark-partings), score only the "
                             "samples holding a weighted frame (val_marked_accuracy: the accuracy on those frames)")
    parser.add_argument("--out", help="write the results as JSON here")
    add_threads(parser)


def _scores_line(scores: dict) -> str:
    """`name value` pairs of a flat score dict (nested dicts left out)."""
    return " ".join(f"{k} {v:.4g}" for k, v in scores.items() if not isinstance(v, dict))


def _validate_run(args: argparse.Namespace) -> int:
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.sft import held_out_validator

    set_threads(args)
    policy = AdaGeoVLNPolicy.from_pretrained(args.policy)
    if args.window_turns is not None:
        policy.use_window_turns(args.window_turns)
    result = held_out_validator(args.data, args.cache, max_samples=args.max_samples,
                                weighted_only=args.marked_windows_only)(policy)
    print(" ".join(f"{k} {v:.4g}" for k, v in result.items()))
    if args.spread:
        from adageovln.training.sft import held_out_answer_spread

        spread = held_out_answer_spread(policy, args.data, args.cache, samples=args.spread)
        result["answer_state_spread"] = spread
        print("answer_state_spread " + " ".join(f"L{k} {v:.3g}" for k, v in enumerate(spread)))
    if args.instruction_swap:
        from adageovln.training.instruction_reliance import instruction_reliance

        groups = instruction_reliance(policy, args.data, args.cache, samples=args.instruction_swap)
        result["instruction_swap"] = groups
        print("window  turns  l1     agree  acc (swapped)   action CE (swapped)")
        for g in groups:
            print(f"{g['group']:<7} {int(g['turns']):<6} {g['l1']:.3f}  {g['agree']:.3f}  {g['accuracy']:.3f} "
                  f"({g['accuracy_swapped']:.3f})   {g['action_ce']:.3f} ({g['action_ce_swapped']:.3f})")
        for g in groups:
            print(f"window {g['group']} L1 by turn: " + " ".join(f"{v:.3f}" for v in g["l1_by_turn"]))
    if args.sibling_pairs:
        from adageovln.training.sibling_pairs import sibling_pair_scores

        pairs = sibling_pair_scores(policy, args.data, args.sibling_pairs, args.cache, max_pairs=args.max_pairs)
        result["sibling_pairs"] = pairs
        print("sibling pairs (blind: pair accuracy 0, log ratio 0): " + _scores_line(pairs))
        for bucket, scores in pairs["by_parting"].items():
            print(f"  parting {bucket}: " + _scores_line(scores))
        if policy.match_head is not None:
            from adageovln.training.sibling_pairs import match_pair_scores

            match = match_pair_scores(policy, args.data, args.sibling_pairs, args.cache, delay=args.match_delay,
                                      max_pairs=args.max_pairs)
            result["match_pairs"] = match
            print("instruction match (blind: pair accuracy 0.5, ce 0.693): " + _scores_line(match))
            for window in ("first_window", "later_windows"):
                if window in match:
                    print(f"  {window}: " + _scores_line(match[window]))
    if args.out:
        import json

        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _mark_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, nargs="+", help="trajectory roots of the source paths")
    parser.add_argument("--siblings", required=True, help="trajectory root of their siblings (a `world siblings` split)")
    parser.add_argument("--weight", type=float, required=True, help="loss multiplier of the frames where a pair parts")
    parser.add_argument("--span", type=int, default=1, help="weighted frames per trajectory from the parting step on")
    parser.add_argument("--out", required=True, help="folder for the new roots (out/NAME per root; frames linked)")


def _mark_run(args: argparse.Namespace) -> int:
    from adageovln.training.sibling_pairs import mark_partings

    result = mark_partings(args.data, args.siblings, args.out, args.weight, args.span)
    print(f"{args.out}: {result['pairs']} pairs, {result['frames']} frames weighted x{args.weight:g}; "
          "the roots' feature caches serve the new roots unchanged")
    return 0


def _mark_changes_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, nargs="+", help="trajectory roots (out/NAME per root; names must differ)")
    parser.add_argument("--weight", type=float, required=True, help="loss multiplier of the frames where the label changes")
    parser.add_argument("--min-run", type=int, default=1,
                        help="weight a change only after a run of at least this many equal labels (default 1: every change)")
    parser.add_argument("--after-turns", action="store_true", help="only the changes that end a run of turns")
    parser.add_argument("--span", type=int, default=1, help="weighted frames from each change on")
    parser.add_argument("--out", required=True, help="folder for the new roots (frames linked)")


def _mark_changes_run(args: argparse.Namespace) -> int:
    from adageovln.errors import InputError
    from adageovln.training.frame_weights import mark_label_changes

    try:
        result = mark_label_changes(args.data, args.out, args.weight, args.min_run, args.span, args.after_turns)
    except InputError:
        raise
    except ValueError as exc:  # the weight, span or min-run
        raise InputError(f"--weight/--span/--min-run: {exc}") from exc
    print(f"{args.out}: {result['frames']} frames of {result['trajectories']} trajectories weighted x{args.weight:g}; "
          "the roots' feature caches serve the new roots unchanged")
    return 0


def _mark_looks_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, nargs="+",
                        help="explorer-teacher trajectory roots (collect-trajectories --teacher explorer; out/NAME per root)")
    parser.add_argument("--episodes", required=True, help="the world dataset root they were collected in")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train")
    parser.add_argument("--weight", type=float, required=True, help="loss multiplier of the frames after a look")
    parser.add_argument("--span", type=int, default=1, help="weighted frames from each look on")
    parser.add_argument("--out", required=True, help="folder for the new roots (frames linked)")


def _mark_looks_run(args: argparse.Namespace) -> int:
    from adageovln.errors import InputError
    from adageovln.training.frame_weights import mark_looks

    try:
        result = mark_looks(args.data, args.out, args.episodes, args.split, args.weight, args.span, args.dataset)
    except InputError:
        raise
    except ValueError as exc:  # the weight or span
        raise InputError(f"--weight/--span: {exc}") from exc
    print(f"{args.out}: {result['looks']} looks through a doorway ({result['looks_next']} at the route's next room), "
          f"{result['frames']} frames of {result['trajectories']} trajectories weighted x{args.weight:g}; the roots' "
          "feature caches serve the new roots unchanged")
    return 0


def _probe_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.training.action_probe import TARGET_CLASSES

    parser.add_argument("--data", required=True, help="training trajectory root")
    parser.add_argument("--cache", help="its GFM feature cache (cache-features); not read with --policy")
    parser.add_argument("--val-data", required=True, help="held-out trajectory root (e.g. val_unseen houses)")
    parser.add_argument("--val-cache", help="its GFM feature cache")
    parser.add_argument("--policy", help="probe this policy checkpoint's own image tokens (its VLM vision tower) "
                                         "instead of cached GFM features")
    parser.add_argument("--depth", type=int, default=23, help="aggregator depth whose features are probed")
    parser.add_argument("--limit", type=int, help="train on the first N trajectories of --data only")
    parser.add_argument("--readout", choices=["linear", "token_mean"], default="linear",
                        help="linear: pooled frame + change; token_mean: per-token MLP averaged over the "
                             "frame's grouped tokens (the policy's readout shape)")
    parser.add_argument("--no-position", action="store_true", help="token_mean without the token position embedding")
    parser.add_argument("--target", choices=list(TARGET_CLASSES), default="actions",
                        help="what the probe reads: the oracle's action, the type of the room the agent stands in, "
                             "the category of the nearest landmark in view or its colour, or the room the nearest "
                             "doorway in view opens into (the last four: built-in world trajectories; need --world)")
    parser.add_argument("--world", help="the world build (adageovln world build --out) whose houses --target "
                                        "rooms|objects|colors|doors reads")
    parser.add_argument("--val-world", help="the world build of --val-data where it is another than --world")
    parser.add_argument("--view-m", type=float, default=3.0,
                        help="--target objects|colors: the farthest a landmark may stand from the agent (m)")
    parser.add_argument("--hfov", type=float, default=90.0,
                        help="--target objects|colors: the camera's horizontal field of view in degrees (default: the "
                             "VLN-CE R2R camera, collect-trajectories' default)")
    parser.add_argument("--marked-only", action="store_true",
                        help="probe only the frames whose frame_weights differ from 1 (both roots), e.g. the frames "
                             "of roots written by mark-looks where the explorer teacher looked through a doorway")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--out", help="write the result JSON here")
    add_threads(parser)


def _probe_run(args: argparse.Namespace) -> int:
    import json

    from adageovln.training.action_probe import TARGET_DESCRIPTIONS, ProbeConfig, action_probe

    set_threads(args)
    config = ProbeConfig(depth=args.depth, epochs=args.epochs, batch=args.batch, lr=args.lr, train_limit=args.limit,
                         readout=args.readout, position=not args.no_position, target=args.target,
                         view_m=args.view_m, hfov_deg=args.hfov, marked_only=args.marked_only)
    policy = None
    if args.policy is not None:
        from adageovln.policy import AdaGeoVLNPolicy

        policy = AdaGeoVLNPolicy.from_pretrained(args.policy).eval()
    result = action_probe(args.data, args.cache, args.val_data, args.val_cache, config, world=args.world, policy=policy,
                          val_world=args.val_world)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    what = TARGET_DESCRIPTIONS[args.target]
    source = f"{args.policy}'s image tokens" if policy is not None else f"depth-{args.depth} GFM features"
    print(f"{args.readout} {what} probe on {source} ({result['features']} inputs, "
          f"{result['samples']['train']} train / {result['samples']['val']} held-out frames): recall per class")
    for split in ("train", "val", "majority_baseline_val"):
        print(f"  {split:22s} " + "  ".join(f"{k} {v:.3f}" for k, v in result[split].items()))
    return 0


def _export_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="policy checkpoint folder (e.g. a run's final/)")
    parser.add_argument("target", help="new folder for the compact copy")
    parser.add_argument("--dtype", choices=("float16", "bfloat16"), default="float16")


def _export_run(args: argparse.Namespace) -> int:
    from adageovln.training.export import export_checkpoint

    sizes = export_checkpoint(args.source, args.target, args.dtype)
    print(f"{args.target}: weights {sizes['weights_bytes_before'] / 1e6:.1f} MB -> {sizes['weights_bytes_after'] / 1e6:.1f} MB")
    return 0


def _route_distance_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.policy.route_distance import DEFAULT_RIDGE, TARGETS

    parser.add_argument("--episodes", nargs="+", required=True, metavar="ROOT",
                        help="dataset roots to fit on (a world build folder, or a VLN-CE data root)")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train", help="the split fitted on (default train)")
    parser.add_argument("--target", default="displacement", choices=TARGETS,
                        help="what is predicted: the straight line from start to goal (default; the Agent compares "
                             "it with its dead-reckoned distance from the start) or the reference path's length "
                             "(compared with the metres its forward moves covered)")
    parser.add_argument("--ridge", type=float, default=DEFAULT_RIDGE, help=f"ridge penalty (default {DEFAULT_RIDGE:g})")
    parser.add_argument("--val-episodes", nargs="+", metavar="ROOT",
                        help="roots whose --val-split episodes are predicted after the fit (held out)")
    parser.add_argument("--val-split", default="val_unseen")
    parser.add_argument("--out", required=True, help="the model's JSON file (`eval --stop-at-route-distance`)")


def _route_distance_run(args: argparse.Namespace) -> int:
    from adageovln.training.route_distance_fit import fit_from_episodes, held_out_report

    model = fit_from_episodes(args.episodes, args.dataset, args.split, args.target, args.ridge)
    r = model.report
    print(f"{args.target}: fitted on {r['episodes']} {args.dataset} {args.split} episodes ({r['words']} words); "
          f"geometric mean {r['geometric_mean_m']:.2f} m")
    if args.val_episodes:
        held = held_out_report(model, args.val_episodes, args.dataset, args.val_split)
        model.report["held_out"] = held
        print(f"held out ({held['episodes']} {args.dataset} {args.val_split} episodes): Pearson r "
              f"{held['pearson_r']:.3f}, mean |log(predicted / true)| {held['mean_abs_log_ratio']:.3f} "
              f"(constant: {held['constant_mean_abs_log_ratio']:.3f})")
    model.save(args.out)
    print(f"wrote {args.out}")
    return 0


def _goal_room_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", nargs="+", required=True, metavar="ROOT",
                        help="built-in world builds whose --split episodes the words are checked on")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train", help="the split checked (default train)")
    parser.add_argument("--out", required=True, help="the words' JSON file (`eval --stop-in-goal-room`)")


def _goal_room_run(args: argparse.Namespace) -> int:
    from adageovln.training.goal_room_fit import goal_room_report, world_goal_room_words

    words = world_goal_room_words()
    report = goal_room_report(words, args.episodes, args.dataset, args.split)
    words.report["checked"] = report
    print(f"the room the instruction names last is the goal room's type in {100 * report['accuracy']:.1f}% of "
          f"{report['episodes']} {args.dataset} {args.split} episodes (names none: {100 * report['unnamed']:.1f}%; "
          f"most common goal room type: {100 * report['majority']:.1f}%)")
    words.save(args.out)
    print(f"wrote {args.out}")
    return 0


def _grow_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="policy checkpoint folder (e.g. a run's final/)")
    parser.add_argument("target", help="new folder for the grown policy")
    parser.add_argument("--add-layers", type=int, default=4,
                        help="decoder layers to append, a multiple of 4 (Qwen3.5's linear x3 + full pattern)")


def _grow_run(args: argparse.Namespace) -> int:
    from adageovln.errors import InputError
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.policy.growth import grow_text_layers

    target = Path(args.target)
    if target.exists():
        raise InputError(f"{target} exists; remove it or choose another folder for the grown policy")
    policy = AdaGeoVLNPolicy.from_pretrained(args.source)
    try:
        grown = grow_text_layers(policy, args.add_layers)
    except ValueError as exc:
        raise InputError(f"--add-layers: {exc}") from exc
    grown.save_pretrained(target)
    before = policy.config.vlm["text_config"]["num_hidden_layers"]
    print(f"{target}: {before} -> {before + args.add_layers} decoder layers (the new ones start as the identity)")
    return 0


COMMANDS: list[Command] = [
    ("pretrain-geometry", "pretrain a small GFM on rendered depth, points and poses (VGGT losses)", _pretrain_geometry_args,
     _pretrain_geometry_run),
    ("pretrain-vision", "pretrain a policy's vision tower on world frames: the landmark in view, its colour, the room",
     _pretrain_vision_args, _pretrain_vision_run),
    ("train-goal-detector", "train a goal detector on world frames: which landmark phrases a frame sees up close, for "
                            "`eval --stop-at-goal-detector`", _goal_detector_args, _goal_detector_run),
    ("train", "policy SFT with the GFM frozen (teacher forcing on action tokens)", _train_args, _train_run),
    ("cache-features", "compute the frozen GFM's features of a trajectory root once (resumable)", _cache_args, _cache_run),
    ("export-checkpoint", "copy a checkpoint with float16 weights (half the size; loads unchanged)", _export_args,
     _export_run),
    ("fit-route-distance", "fit how far an instruction's route goes (word counts -> metres), for "
                           "`eval --stop-at-route-distance`", _route_distance_args, _route_distance_run),
    ("goal-room-words", "write the words that name the goal's room type (the room an instruction names last), for "
                        "`eval --stop-in-goal-room`", _goal_room_args, _goal_room_run),
    ("grow-policy", "append decoder layers to a trained policy, starting as the identity (same logits)", _grow_args,
     _grow_run),
    ("validate-sft", "teacher-forced loss, accuracy and AUC per action of a policy on held-out trajectories",
     _validate_args, _validate_run),
    ("mark-partings", "weight the frames where paths and their siblings part (only the instruction tells them apart)",
     _mark_args, _mark_run),
    ("mark-label-changes", "weight the frames where the label changes (the ends of turn runs: copying the last answer "
                           "fails there)", _mark_changes_args, _mark_changes_run),
    ("mark-looks", "weight the frames where the explorer teacher has looked through a doorway (go through it or on: "
                   "the instruction's room against the view)", _mark_looks_args, _mark_looks_run),
    ("probe-actions", "how well a small probe reads the oracle's actions (or the room type) from cached GFM "
                      "features (held out)",
     _probe_args, _probe_run),
]
