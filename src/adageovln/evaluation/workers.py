"""One evaluation as N local worker processes, without torchrun.

Each worker is a rank of the runner's usual sharding (`RANK` / `WORLD_SIZE` in its environment,
scene-grouped `rank::world`): it runs `adageovln eval --config RUN/workers/config.json --out RUN
--resume` and appends to its own rank file; the last one to finish merges. The parent process
builds the world split first (so that workers never race to build it), shows one progress bar
with the live SR over every rank file, and returns the merged summary. Results already written
stay whatever happens: a worker that fails leaves its finished episodes, and the error names its
log and the command that resumes the run.

The parent validates the inputs first (`runner.check_inputs`, which also builds the world split);
`resolve_workers(config, planned)`: `config.workers`, or with None one worker per CPU core the
process may use (1 on a GPU), never more than the planned episodes (when counted).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from typing import Any

from adageovln.evaluation.config import EvalConfig

POLL_SECONDS = 1.0
LOG_TAIL = 3000


def resolve_workers(config: EvalConfig, planned: int | None) -> int:
    """How many worker processes run `planned` episodes (None: not counted, no cap); >= 1."""
    from adageovln.evaluation.runner import resolve_device

    if config.workers is not None:
        workers = config.workers
    elif resolve_device(config.device).type == "cpu":
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    else:
        workers = 1
    return max(1, workers if planned is None else min(workers, planned))


class WorkerFailed(RuntimeError):
    """A worker process exited with an error (the message holds its log's tail)."""


def run_workers(config: EvalConfig, resume: bool, workers: int, total: int | None = None) -> dict[str, Any]:
    """Run the evaluation as `workers` processes (`total`: planned episodes, for the progress bar;
    validate the inputs before, see `runner.check_inputs`); returns the merged summary."""
    from adageovln.evaluation.results import run_records
    from adageovln.evaluation.runner import prepare_run_dir

    run_dir = prepare_run_dir(config, resume)
    folder = run_dir / "workers"
    folder.mkdir(exist_ok=True)
    worker_config = folder / "config.json"
    config.save(worker_config)
    command = [sys.executable, "-m", "adageovln.cli", "eval", "--config", str(worker_config), "--out", str(run_dir),
               "--resume", "--no-progress"]
    threads = str(config.threads or 1)
    children = []
    for rank in range(workers):
        env = dict(os.environ, RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(workers),
                   OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", threads))
        log = open(folder / f"rank{rank}of{workers}.log", "w")  # noqa: SIM115 (closed after the child ends)
        children.append((subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    progress = _progress(total, workers, config.progress)
    try:
        while any(child.poll() is None for child, _ in children):
            if progress is not None:
                _show(progress, run_records(run_dir))
            time.sleep(POLL_SECONDS)
        if progress is not None:
            _show(progress, run_records(run_dir))
    except BaseException:
        for child, _ in children:
            child.terminate()
        raise
    finally:
        if progress is not None:
            progress.close()
        for child, log in children:
            child.wait()
            log.close()
    failed = [(rank, child.returncode) for rank, (child, _) in enumerate(children) if child.returncode != 0]
    if failed:
        rank, code = failed[0]
        tail = (folder / f"rank{rank}of{workers}.log").read_text()[-LOG_TAIL:]
        raise WorkerFailed(
            f"worker rank {rank} of {workers} exited with status {code} (log: {folder}/rank{rank}of{workers}.log); "
            f"finished episodes are kept, resume with `adageovln eval --config {run_dir}/config.json --out {run_dir} "
            f"--resume`:\n{tail}"
        )
    from adageovln.evaluation.results import merge_run

    return merge_run(run_dir)


def _progress(total: int | None, workers: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"episodes ({workers} workers)", unit="ep", dynamic_ncols=True)


def _show(progress, records: list[dict[str, Any]]) -> None:
    if len(records) == progress.n:
        return
    successes = [float(r["metrics"]["success"]) for r in records]
    progress.set_postfix(SR=f"{100 * sum(successes) / len(successes):.1f}%", refresh=False)
    progress.update(len(records) - progress.n)


def in_a_rank() -> bool:
    """Whether this process is already one rank of a sharded run (torchrun or a worker)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ

