"""The evaluation subcommands of `adageovln` (`eval`, `ablate`, `report`, `compare`, `merge`,
`metrics`): flag parsing only.

Kept import-light: everything heavy is imported inside the `run` functions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from adageovln.cli.common import Command, add_device, add_threads, path_range
from adageovln.constants import SUCCESS_DISTANCE


def _episodes(text: str) -> int | None:
    if text == "all":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--num-episodes takes a positive integer or 'all', got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--num-episodes must be >= 1, got {value}")
    return value


def _budget(text: str) -> str | int | None:
    if text == "default":
        return None
    return int(text) if text.isdigit() else text


# Flags of `eval` that map one-to-one onto EvalConfig fields (flag -> field).
_CONFIG_FLAGS = {
    "checkpoint": "checkpoint", "fusion": "fusion", "backend": "backend", "dataset": "dataset", "split": "split",
    "data_dir": "data_dir", "retention": "retention", "budget": "budget", "budget_profile": "budget_profile",
    "paths": "paths", "num_episodes": "num_episodes", "episode_selection": "episode_selection", "max_steps": "max_steps",
    "force_stop_at": "force_stop_at",
    "camera_preset": "camera_preset", "decoding": "decoding", "stop_threshold": "stop_threshold",
    "stop_after_forward": "stop_after_forward", "turn_when_blocked": "turn_when_blocked",
    "stop_at_route_distance": "route_distance_model", "route_distance_factor": "route_distance_factor",
    "stop_in_goal_room": "goal_room_words", "goal_room_calls": "goal_room_calls",
    "goal_room_threshold": "goal_room_threshold", "goal_room_after": "goal_room_after",
    "stop_at_goal_detector": "goal_detector", "detector_threshold": "goal_detector_threshold",
    "detector_calls": "goal_detector_calls", "detector_room": "goal_detector_room",
    "window_turns": "window_turns", "room_oracle": "room_oracle", "instruction": "instruction", "seed": "seed", "view_episodes": "view_episodes",
    "out": "output_dir", "device": "device", "threads": "threads", "workers": "workers",
}
_UNSET = object()


def eval_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.checkpoints import CHECKPOINT_ENV
    from adageovln.evaluation.config import EPISODE_SELECTIONS, MAIN_JOB_EPISODES
    from adageovln.evaluation.instructions import INSTRUCTION_SOURCES

    d = argparse.SUPPRESS
    parser.description = (
        "Evaluate a checkpoint. Without arguments: the main job, the shipped small checkpoint "
        f"(installed with the package; ${CHECKPOINT_ENV} overrides it) on the built-in world's R2R-CE val_unseen "
        f"split ({MAIN_JOB_EPISODES} episodes), built on first use under $ADAGEOVLN_DATA (default ./data); "
        "results in runs/main."
    )
    parser.add_argument("--config", help="an EvalConfig JSON file (strict); the flags below override it")
    parser.add_argument("--checkpoint", default=d, help="policy checkpoint folder (default: the shipped small checkpoint)")
    parser.add_argument("--fusion", default=d, help="fusion mapping the checkpoint must have (none, single_deep, deep_x3, hierarchical)")
    parser.add_argument("--backend", default=d, choices=("world", "habitat"))
    parser.add_argument("--dataset", default=d, choices=("r2r", "rxr"))
    parser.add_argument("--split", default=d, help="split name (default val_unseen)")
    parser.add_argument("--data-dir", default=d, help="world build folder, or habitat's data/datasets root")
    parser.add_argument("--retention", default=d, help="retention policy (navigation, start_recent_8+24, start_recent_8+48, ghost, infinite, full, navigation_wo_*)")
    parser.add_argument("--budget", default=d, type=_budget, help="600K, 800K, 900K, 1.2M (scaled to the GFM), a layer-token count, or 'default'")
    parser.add_argument("--budget-profile", default=d, help="per-layer budget profile (ghost-vggt-1b, uniform or a JSON file)")
    parser.add_argument("--paths", default=d, type=path_range, metavar="START:STOP",
                        help="only the split's reference paths START..STOP-1 (file order, as collect-trajectories "
                        "counts them; STOP may be empty), before --num-episodes chooses: e.g. --split train "
                        "--paths 0:340 runs the closed loop on the paths a policy trained on")
    parser.add_argument("--num-episodes", default=d, type=_episodes, help=f"N episodes of the split, or 'all' (default {MAIN_JOB_EPISODES})")
    parser.add_argument("--episode-selection", default=d, choices=EPISODE_SELECTIONS,
                        help="which N: spread evenly over the split (default), evenly over its houses and then "
                        "inside each (houses), or the first N in file order")
    parser.add_argument("--max-steps", default=d, type=int, help="episode step limit (VLN-CE: 500; reaching it without STOP fails)")
    parser.add_argument("--force-stop-at", default=d, type=int,
                        help="PROTOCOL DEVIATION (JanusVLN): force STOP once this many steps were taken; off by default")
    parser.add_argument("--camera-preset", default=d, help="world: vlnce_224 or streamvln_640x480; habitat: streamvln, vlnce_224, rxr_challenge")
    parser.add_argument("--decoding", default=d, choices=("scores", "generate"))
    parser.add_argument("--room-oracle", default=d, action="store_true",
                        help="DIAGNOSTIC for a policy with room hints: the world tells each turn the room the agent "
                             "stands in, instead of the policy naming it")
    parser.add_argument("--stop-threshold", default=d, type=float,
                        help="decision rule beside argmax: STOP exactly when P(STOP) >= this, else the best other action; tune it "
                             "on another split (default: off); inf never stops, a run `stop-rules` scores")
    parser.add_argument("--stop-after-forward", default=d, type=int,
                        help="decision rule beside argmax: no STOP before the agent took this many MOVE_FORWARD "
                             "actions (its odometry); tune it on another split with `stop-rules` (default: 0, off)")
    parser.add_argument("--turn-when-blocked", default=d, action="store_true",
                        help="decision rule beside argmax: after a MOVE_FORWARD that left the view unchanged (a "
                             "bump), the next call may not answer MOVE_FORWARD (default: off)")
    parser.add_argument("--stop-at-route-distance", default=d, metavar="MODEL.json",
                        help="decision rule beside argmax: STOP once the agent's dead-reckoned odometry reaches "
                             "--route-distance-factor x the distance this model (`adageovln fit-route-distance`) "
                             "predicts from the instruction (default: off)")
    parser.add_argument("--route-distance-factor", default=d, type=float,
                        help="with --stop-at-route-distance: STOP at this multiple of the prediction (default 1)")
    parser.add_argument("--stop-in-goal-room", default=d, metavar="WORDS.json",
                        help="decision rule beside argmax, for a policy with a sub-goal head of the room it stands in "
                             "(--subgoal-target here): STOP once the head has given the room type the instruction "
                             "names last (these words: `adageovln goal-room-words`) at least --goal-room-threshold "
                             "at the last --goal-room-calls calls (default: off)")
    parser.add_argument("--goal-room-calls", default=d, type=int,
                        help="with --stop-in-goal-room: calls in a row the head must name the goal's room (default 4)")
    parser.add_argument("--goal-room-threshold", default=d, type=float,
                        help="with --stop-in-goal-room: the head's least probability of the goal's room (default 0.5)")
    parser.add_argument("--goal-room-after", default=d, type=float,
                        help="with --stop-in-goal-room and --stop-at-route-distance: not before the odometry reached "
                             "this fraction of the route model's prediction (default 0: from the first call)")
    parser.add_argument("--stop-at-goal-detector", default=d, metavar="DETECTOR",
                        help="decision rule beside argmax: STOP once this goal detector (`adageovln "
                             "train-goal-detector`) gives the landmark of the instruction's stop clause at least "
                             "--detector-threshold at the last --detector-calls calls (default: off)")
    parser.add_argument("--detector-threshold", default=d, type=float,
                        help="with --stop-at-goal-detector: the least P(goal landmark in view) (default 0.5)")
    parser.add_argument("--detector-calls", default=d, type=int,
                        help="with --stop-at-goal-detector: calls in a row it must reach it (default 2)")
    parser.add_argument("--detector-room", default=d, action=argparse.BooleanOptionalAction,
                        help="with --stop-at-goal-detector: the score is P(landmark) x P(standing in the room type "
                             "the instruction names last) (default: on; --no-detector-room: P(landmark) alone)")
    parser.add_argument("--window-turns", default=d, type=int,
                        help="a dialogue checkpoint's window length at inference (turns per window, each window "
                        "re-prefilled with the instruction; default: the checkpoint's own), a diagnostic")
    parser.add_argument("--instruction", default=d, choices=INSTRUCTION_SOURCES,
                        help="own (default), or other_path: each episode reads another path's instruction in the "
                        "same house, a language control to `compare` with the own run")
    parser.add_argument("--seed", default=d, type=int)
    parser.add_argument("--view-episodes", default=d, type=int, help="episodes per rank whose frames are kept for the report")
    parser.add_argument("--out", default=d, help="run folder (default runs/main for the main job, else runs/<name>-<hash>)")
    add_device(parser, default=d, help="auto, cpu, cuda, cuda:1 ...")
    add_threads(parser, default=d, help="torch CPU threads")
    parser.add_argument("--workers", default=d, type=int,
                        help="local worker processes, one rank each (default: one per CPU core on CPU, 1 on a GPU)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out (skips finished episodes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace):
    """(EvalConfig, resume) of the `eval` flags (`evaluation.config.resolve_eval_config`)."""
    from adageovln.evaluation.config import resolve_eval_config

    overrides = {key: getattr(args, flag) for flag, key in _CONFIG_FLAGS.items() if getattr(args, flag, _UNSET) is not _UNSET}
    overrides["progress"] = not getattr(args, "no_progress", False)
    return resolve_eval_config(getattr(args, "config", None), overrides, bool(getattr(args, "resume", False)))


def eval_run(args: argparse.Namespace) -> int:
    """Bad input is an InputError (one line, status 2, see `adageovln.cli.main`), found before the
    run folder is written; a worker that fails is reported with its log and the resume command."""
    from adageovln.evaluation.runner import check_inputs, run_eval
    from adageovln.evaluation.tables import run_report
    from adageovln.evaluation.workers import WorkerFailed, in_a_rank, resolve_workers, run_workers

    config, resume = config_from_args(args)
    if in_a_rank():  # one rank of torchrun (or of a parent's workers): it runs its own shard
        summary = run_eval(config, resume=resume)
    else:
        total = len(check_inputs(config))
        workers = resolve_workers(config, total)
        try:
            summary = run_workers(config, resume, workers, total) if workers > 1 else run_eval(config, resume=resume)
        except WorkerFailed as exc:
            print(f"adageovln eval: {exc}", file=sys.stderr)
            return 2
    if summary is None:
        print(f"this rank is done; the last rank to finish writes {config.output_dir}/summary.json "
              f"(or run `adageovln merge {config.output_dir}`)")
        return 0
    print(run_report(summary))
    print(f"results: {config.output_dir}/summary.json, episodes.jsonl; report: adageovln report {config.output_dir}")
    return 0


def merge_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run folder (holds config.json, plan.json, episodes.rank*.jsonl)")
    parser.add_argument("--json", action="store_true", help="print the summary JSON")


def merge_run_command(args: argparse.Namespace) -> int:
    from adageovln.evaluation.results import merge_run
    from adageovln.evaluation.tables import run_report

    summary = merge_run(args.run)
    print(json.dumps(summary, indent=2) if args.json else run_report(summary))
    if not summary["complete"]:
        print(f"{len(summary['missing'])} planned episodes have no record (a rank died or is still running); "
              f"resume with `adageovln eval --config {args.run}/config.json --out {args.run} --resume`", file=sys.stderr)
    return 0


def report_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run folder of `adageovln eval` or of `adageovln ablate`")
    parser.add_argument("--out", help="report folder (default RUN/report)")
    parser.add_argument("--max-episodes", type=int, default=50, help="per-episode rows in the table")


def report_run(args: argparse.Namespace) -> int:
    from adageovln.evaluation.report import write_report

    index = write_report(args.run, args.out, max_episodes=args.max_episodes)
    print(f"wrote {index} (static files; open it in a browser)")
    return 0


def ablate_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.evaluation.ablation import SUITES
    from adageovln.evaluation.config import EPISODE_SELECTIONS

    parser.add_argument("table", choices=sorted(SUITES), help="; ".join(f"{k}: {v.title}" for k, v in SUITES.items()))
    parser.add_argument("--checkpoint", default=None, help="checkpoint for table4/table5/fig3 (default: the shipped one)")
    parser.add_argument("--checkpoints", nargs="+", default=None, metavar="VARIANT=PATH",
                        help="table3/fig3: one checkpoint per fusion variant, e.g. none=ckpt/none hierarchical=ckpt/small")
    parser.add_argument("--retention", default=None,
                        help="table3/fig3(a): the retention of every fusion row (default start_recent_8+48)")
    parser.add_argument("--num-episodes", type=_episodes, default=None, help="episodes per row (default 10)")
    parser.add_argument("--episode-selection", default="spread", choices=EPISODE_SELECTIONS,
                        help="which episodes: spread evenly over the split (default) or the first N")
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--backend", default="world", choices=("world", "habitat"))
    parser.add_argument("--camera-preset", default=None)
    add_device(parser, default="auto")
    add_threads(parser, default=None)
    parser.add_argument("--out", default=None, help="suite folder (default runs/ablate-<table>)")
    parser.add_argument("--rows", nargs="+", default=None, help="run only these rows (names as in the table)")
    parser.add_argument("--no-progress", action="store_true")


def ablation_config(args: argparse.Namespace):
    """The `AblationConfig` of the `ablate` flags."""
    from adageovln.evaluation.ablation import AblationConfig

    return AblationConfig(
        table=args.table, checkpoint=args.checkpoint, checkpoints=tuple(args.checkpoints) if args.checkpoints else None,
        retention=args.retention, num_episodes=args.num_episodes, episode_selection=args.episode_selection,
        max_steps=args.max_steps, dataset=args.dataset, split=args.split, data_dir=args.data_dir, backend=args.backend,
        camera_preset=args.camera_preset, device=args.device, threads=args.threads, out=args.out,
        rows=tuple(args.rows) if args.rows else None, progress=not args.no_progress)


def ablate_run(args: argparse.Namespace) -> int:
    from adageovln.evaluation.ablation import run_suite

    print(run_suite(ablation_config(args)))
    return 0


def compare_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.evaluation.paired import DIRECTION

    parser.description = (
        "Compare two evaluations episode by episode: per metric the means, the mean difference A - B with a "
        "bootstrap interval, on how many episodes each is better, and the exact sign test."
    )
    parser.add_argument("a", help="an `adageovln eval` run folder or a world-rollouts .jsonl file")
    parser.add_argument("b", help="the same for the other policy, on the same episodes")
    parser.add_argument("--metrics", nargs="+", default=None, choices=list(DIRECTION), help="default: all of them")
    parser.add_argument("--resamples", type=int, default=10000, help="bootstrap resamples (default 10000)")
    parser.add_argument("--confidence", type=float, default=0.95, help="interval level (default 0.95)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--names", nargs=2, default=("A", "B"), metavar=("A", "B"), help="column names")
    parser.add_argument("--out", default=None, help="also write the result as JSON here")


def compare_run(args: argparse.Namespace) -> int:
    from adageovln.evaluation.paired import compare, format_comparison, load_episode_metrics
    from adageovln.evaluation.results import write_json

    result = compare(load_episode_metrics(args.a), load_episode_metrics(args.b), metrics=args.metrics,
                     resamples=args.resamples, confidence=args.confidence, seed=args.seed)
    result = {"a": str(args.a), "b": str(args.b), **result}
    if args.out:
        write_json(Path(args.out), result)
    print(format_comparison(result, *args.names))
    return 0


def _metrics_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trajectories", required=True, help="a .jsonl of per-episode trajectory records")
    parser.add_argument("--gt", help="the {split}_gt.json.gz file (enables nDTW / SDTW)")
    parser.add_argument("--exact-dtw", action="store_true", help="exact DTW instead of fastdtw (radius 1)")
    parser.add_argument("--success-distance", type=float, default=SUCCESS_DISTANCE)
    parser.add_argument("--out", help="write {summary, episodes} JSON here")


def _metrics_run(args: argparse.Namespace) -> int:
    import json

    from adageovln.envs.measures import MetricsConfig
    from adageovln.evaluation.metrics import recompute

    config = MetricsConfig(success_distance=args.success_distance, exact_dtw=args.exact_dtw)
    episodes, summary = recompute(args.trajectories, args.gt, config)
    print(f"{summary['episodes']} episodes")
    for key, mean in summary["mean"].items():
        bad = summary["non_finite"][key]
        shown = "n/a" if mean is None else f"{mean:.4f}"
        print(f"  {key:<24} {shown:>10}" + (f"   ({bad} non-finite, excluded)" if bad else ""))
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(json.dumps({"summary": summary, "episodes": episodes}, indent=2) + "\n")
    return 0


def _stop_rules_args(parser: argparse.ArgumentParser) -> None:
    from adageovln.evaluation.stop_rules import DEFAULT_MIN_FORWARDS

    parser.add_argument("run", help="folder of an `adageovln eval ... --stop-threshold inf` run (the agent never stopped)")
    parser.add_argument("--min-forward", type=int, nargs="+", default=list(DEFAULT_MIN_FORWARDS),
                        help="the `--stop-after-forward` values to score (default: a grid from 0)")
    parser.add_argument("--thresholds", type=float, nargs="*", default=[],
                        help="P(STOP) thresholds to score beside the argmax (`--stop-threshold`)")
    parser.add_argument("--goal-view", type=float, nargs="*", default=[], metavar="M",
                        help="also score the ceiling \"STOP at the first call that sees the goal landmark within M "
                             "m\" (a perfect goal detector; built-in world runs only)")
    parser.add_argument("--goal-room", type=int, nargs="*", default=[], metavar="N",
                        help="also score the ceiling \"STOP once in the goal's room for N steps\" (a perfect room "
                             "classifier; built-in world runs only)")
    parser.add_argument("--route-distance", metavar="MODEL.json", nargs="+", default=[],
                        help="also score `eval --stop-at-route-distance MODEL.json` (alone and beside the argmax)")
    parser.add_argument("--route-factors", type=float, nargs="+", default=[1.0], metavar="F",
                        help="with --route-distance: the --route-distance-factor values to score (default 1)")
    parser.add_argument("--goal-room-words", metavar="WORDS.json",
                        help="also score `eval --stop-in-goal-room WORDS.json` (a run of a policy with a 'here' head)")
    parser.add_argument("--room-calls", type=int, nargs="+", default=[4], metavar="N",
                        help="with --goal-room-words: the --goal-room-calls values (default 4)")
    parser.add_argument("--room-thresholds", type=float, nargs="+", default=[0.5], metavar="P",
                        help="with --goal-room-words: the --goal-room-threshold values (default 0.5)")
    parser.add_argument("--room-afters", type=float, nargs="+", default=[0.0], metavar="A",
                        help="with --goal-room-words: the --goal-room-after values (default 0; > 0 needs "
                             "--room-route)")
    parser.add_argument("--room-route", metavar="MODEL.json",
                        help="with --goal-room-words: the route-distance model of --goal-room-after (and of "
                             "--room-route-factor)")
    parser.add_argument("--room-route-factor", type=float, nargs="+", default=[], metavar="F",
                        help="with --room-route: also score each row with the route-distance STOP at F x the "
                             "prediction beside it (the run's --route-distance-factor)")
    parser.add_argument("--goal-detector", metavar="DETECTOR",
                        help="also score `eval --stop-at-goal-detector DETECTOR` (built-in world runs: the call "
                             "frames are rendered again from the recorded poses)")
    parser.add_argument("--detector-thresholds", type=float, nargs="+", default=[0.5], metavar="P",
                        help="with --goal-detector: the --detector-threshold values (default 0.5)")
    parser.add_argument("--detector-calls", type=int, nargs="+", default=[2], metavar="N",
                        help="with --goal-detector: the --detector-calls values (default 2)")
    parser.add_argument("--detector-rooms", nargs="+", choices=("on", "off"), default=["on"],
                        help="with --goal-detector: score with the room factor (on, eval --detector-room), without "
                             "it (off), or both (default: on)")
    parser.add_argument("--detector-route", metavar="MODEL.json",
                        help="with --goal-detector: also score each row with the route-distance STOP of this model "
                             "beside it, at each --detector-route-factor")
    parser.add_argument("--detector-route-factor", type=float, nargs="+", default=[], metavar="F",
                        help="with --detector-route: the --route-distance-factor values of those rows")
    parser.add_argument("--detector-probabilities", metavar="FILE.json",
                        help="with --goal-detector: keep the per-call probabilities in this file and read them "
                             "from it when it exists for the same run and detector (rendering is the slow part)")
    parser.add_argument("--out", help="write the rows (JSON)")


def _stop_rules_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from adageovln.evaluation.stop_rules import (
        goal_views,
        markdown,
        never_stopping_records,
        run_houses,
        score_goal_room,
        score_goal_room_head,
        score_goal_view,
        score_route_distance,
        score_rules,
    )
    from adageovln.policy.route_distance import RouteDistanceModel

    records = never_stopping_records(args.run)
    rows = score_rules(records, tuple(args.min_forward), (None, *args.thresholds))
    for model in args.route_distance:
        rows += score_route_distance(records, RouteDistanceModel.load(model), args.route_factors)
    if args.goal_view:
        views, hfov = goal_views(args.run, records)
        rows += score_goal_view(records, views, args.goal_view, hfov)
    if args.goal_room:
        rows += score_goal_room(records, run_houses(args.run, records, "--goal-room"), args.goal_room)
    if args.goal_room_words:
        from adageovln.policy.goal_room import GoalRoomWords

        words = GoalRoomWords.load(args.goal_room_words)
        route = RouteDistanceModel.load(args.room_route) if args.room_route else None
        for factor in [None, *args.room_route_factor]:
            rows += score_goal_room_head(records, words, args.room_calls, args.room_thresholds, args.room_afters,
                                         route, factor)
    if args.goal_detector:
        from adageovln.evaluation.detector_rules import cached_probabilities, score_goal_detector

        probabilities = cached_probabilities(args.run, records, args.goal_detector, args.detector_probabilities)
        route = RouteDistanceModel.load(args.detector_route) if args.detector_route else None
        for factor in [None, *(args.detector_route_factor if route else [])]:
            rows += score_goal_detector(records, probabilities, args.detector_thresholds, args.detector_calls,
                                        [r == "on" for r in args.detector_rooms], route, factor)
    print(f"{args.run}: {len(records)} episodes")
    print(markdown(rows))
    if args.out:
        Path(args.out).write_text(json.dumps({"run": str(args.run), "episodes": len(records), "rows": rows}, indent=1) + "\n")
    return 0


def _stop_signal_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="folder of an `adageovln eval` run in the built-in world")
    parser.add_argument("--view-m", type=float, default=3.0, metavar="M",
                        help="a call 'sees the goal' when the goal landmark is in view within M m (default 3)")
    parser.add_argument("--out", help="write the AUCs (JSON)")


def _stop_signal_run(args: argparse.Namespace) -> int:
    from adageovln.errors import DatasetError
    from adageovln.evaluation.results import run_records
    from adageovln.evaluation.stop_rules import goal_views
    from adageovln.evaluation.stop_signal import signal_aucs

    records = run_records(args.run)
    if not records:
        raise DatasetError(f"{args.run} holds no finished episodes yet")
    missing = [r.get("episode_id") for r in records if "p_stop" not in r or "headings" not in r]
    if missing:
        raise DatasetError(f"{args.run}: episodes {missing[:3]} have no per-call p_stop or headings (recorded before "
                           "they were); rerun the evaluation with this version")
    views, hfov = goal_views(args.run, records)
    result = signal_aucs(records, views, args.view_m, hfov)
    print(f"{args.run}: {len(records)} episodes, {result['calls']} calls; within {SUCCESS_DISTANCE:g} m of the goal: "
          f"{result['positives']['within_radius']}, seeing its landmark within {args.view_m:g} m: "
          f"{result['positives']['sees_goal']}")
    for signal, aucs in result["auc"].items():
        shown = "  ".join(f"{fact} {'n/a' if auc is None else f'{auc:.3f}'}" for fact, auc in aucs.items())
        print(f"  AUC of {signal:<12} {shown}")
    if args.out:
        Path(args.out).write_text(json.dumps({"run": str(args.run), "episodes": len(records), **result}, indent=1) + "\n")
    return 0


COMMANDS: list[Command] = [
    ("eval", "evaluate a checkpoint (no arguments: the main job on the built-in world)", eval_args, eval_run),
    ("ablate", "run one of the paper's ablation suites (table3, table4, table5, fig3)", ablate_args, ablate_run),
    ("report", "write the static HTML report of a run or suite", report_args, report_run),
    ("compare", "compare two evaluations episode by episode (paired differences, bootstrap interval, sign test)",
     compare_args, compare_run),
    ("merge", "merge the per-rank results of a run (offline, works if a rank died)", merge_args, merge_run_command),
    ("stop-rules", "score STOP rules (argmax, P(STOP) thresholds, no STOP before N forward moves, the goal-view "
     "ceiling) exactly from one never-stopping eval run", _stop_rules_args, _stop_rules_run),
    ("stop-signal", "how well each per-call signal (P(STOP), a goal_view or goal-distance head) ranks the calls near or in view of the "
     "goal on the run's own walk (AUC; built-in world runs)", _stop_signal_args, _stop_signal_run),
    ("metrics", "recompute VLN-CE metrics offline from saved trajectories and a gt file", _metrics_args, _metrics_run),
]
