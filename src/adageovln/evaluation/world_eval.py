"""The built-in world's rollouts: an actor through episodes of a world dataset, VLN-CE summary.

`evaluate_in_world` runs an actor (`adageovln.evaluation.rollouts`: the streaming `Agent` through
`policy_actor`, or a trivial baseline) through episodes of a world dataset (`adageovln world build`
output) and aggregates the world's own VLN-CE metrics (`adageovln.evaluation.metrics`: SR =
success, SPL, NE = distance_to_goal, OS = oracle_success, nDTW against the split's gt).
"""

from __future__ import annotations

from pathlib import Path

from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS
from adageovln.errors import RunFolderError
from adageovln.evaluation.rollouts import Actor, run_episodes


def world_env(root: str | Path, dataset: str = "r2r", split: str = "val_unseen", camera_preset: str = DEFAULT_CAMERA_PRESET,
              with_gt: bool = True, render_depth: bool = True, max_steps: int = MAX_STEPS):
    """(WorldEnv over the saved houses of `root`, episodes of (dataset, split))."""
    from adageovln.data.episodes import find_episode_file, find_gt_file, load_episodes, load_gt
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

    root = Path(root)
    episodes = load_episodes(root, dataset, split)
    gt = None
    if with_gt:
        gt_file = find_gt_file(find_episode_file(root, dataset, split))
        gt = load_gt(gt_file) if gt_file.exists() else None
    env = WorldEnv(WorldEnvConfig(camera_preset=camera_preset, render_depth=render_depth, max_steps=max_steps),
                   scenes_dir=root / "scenes", gt=gt)
    return env, episodes


def summarize(records: list[dict]) -> dict[str, float]:
    """SR, SPL, NE, OS, nDTW (paper's reporting, `tables.METRIC_COLUMNS`: NE in metres, the rest
    ×100) over finite values."""
    from adageovln.evaluation.metrics import aggregate
    from adageovln.evaluation.tables import metric_value

    agg = aggregate(records)
    summary = {"metrics": agg}
    shown = {name: metric_value(summary, key) for name, key in
             (("SR", "success"), ("SPL", "spl"), ("NE", "distance_to_goal"), ("OS", "oracle_success"), ("nDTW", "ndtw"),
              ("steps", "steps"))}
    return {"episodes": agg["episodes"], **shown, "non_finite": {k: v for k, v in agg["non_finite"].items() if v}}


def evaluate_in_world(root, actor: Actor, split: str = "val_unseen", num: int | None = None, dataset: str = "r2r",
                      out: str | Path | None = None, max_steps: int = MAX_STEPS, resume: bool = False) -> dict:
    """Summary over `num` episodes spread evenly over the split (all by default: index i·len/num);
    per-episode records are appended to `out` (jsonl) as they finish when given. `max_steps`: the
    episode step limit (500 = the VLN-CE protocol; lower only for quick periodic validation).

    An `out` that already holds records is an error unless `resume`: then its episodes are not
    run again and the summary covers them too. Resuming is up to the caller to keep the actor and
    `max_steps` the same; records of episodes outside this selection are an error.
    """
    from adageovln.evaluation.results import append_record, read_records, repair_tail
    from adageovln.evaluation.runner import spread_evenly

    done: dict[str, dict] = {}
    if out is not None:  # checked before the env is built, so a wrong --out fails at once
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        done = {str(r["episode_id"]): r for r in read_records(out)}
        if done and not resume:
            raise RunFolderError(f"{out} already holds {len(done)} episode records; pass --resume to go on "
                                 f"with it or choose another --out")
        repair_tail(out)
    env, episodes = world_env(root, dataset, split, render_depth=False, max_steps=max_steps)
    try:
        episodes = spread_evenly(episodes, num)
        stray = sorted(set(done) - {str(e.episode_id) for e in episodes})
        if stray:
            raise RunFolderError(f"{out} holds episodes {stray[:5]} that this selection (--split {split}, --num {num}) "
                                 f"does not contain; resume with the flags that wrote it")
        records = []
        for episode in episodes:
            if str(episode.episode_id) in done:
                records.append(done[str(episode.episode_id)])
                continue
            rec = run_episodes(env, [episode], actor)[0]
            records.append(rec)
            if out is not None:
                append_record(out, rec)
    finally:
        env.close()
    return summarize(records)
