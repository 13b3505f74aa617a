"""Speed of the built-in world: env steps/s (render + dynamics) at 224x224 and 640x480, dynamics
only, geodesic queries/s from a cached distance field, and distance-field (Dijkstra) builds/s.

    python benchmarks/bench_world.py [--steps 1500] [--threads 1 0]

Each `--threads` value runs in its own process with LP_NUM_THREADS set (Mesa llvmpipe's raster
threads; 1 = one core, 0 = Mesa's default); torch/numpy threads are pinned to 1. Prints a table
and writes benchmarks/results/bench_world.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from adageovln.compute import format_machine, machine_report


def measure(steps: int) -> dict:
    import numpy as np

    from adageovln.data.episodes import Episode
    from adageovln.envs.base import heading_to_quaternion
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.envs.world.generator import house_name
    from adageovln.envs.world.scenes import SceneStore

    store = SceneStore()
    scene = house_name("train", 0)
    grid = store.grid(scene, 0.1)
    rng = np.random.default_rng(0)
    free = grid.free_cells()

    def episode(i):
        a = grid.cell_center(*free[rng.integers(len(free))])
        b = grid.cell_center(*free[rng.integers(len(free))])
        return Episode(str(i), str(i), scene, tuple(a), tuple(heading_to_quaternion(rng.uniform(-3, 3))), tuple(b),
                       3.0, [tuple(a), tuple(b)], "bench")

    episodes = [episode(i) for i in range(8)]
    actions = rng.choice([1, 1, 1, 2, 3], size=steps)
    out = {}
    for name, cfg in (("224x224 rgb+depth", WorldEnvConfig(camera_preset="vlnce_224")),
                      ("224x224 rgb", WorldEnvConfig(camera_preset="vlnce_224", render_depth=False)),
                      ("640x480 rgb+depth", WorldEnvConfig(camera_preset="streamvln_640x480")),
                      ("dynamics only", WorldEnvConfig(render_rgb=False, render_depth=False))):
        env = WorldEnv(cfg, store=store)
        for e in episodes:  # warm-up: fields, mesh upload, shaders
            env.reset(e)
        env.reset(episodes[0])
        k = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions:
            _, done, _ = env.step(int(a))
            if done:
                k += 1
                env.reset(episodes[k % len(episodes)])
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        # process CPU time counts every thread of this process: on a shared machine it is what one
        # core would need, wall time is what this machine gave
        out[name] = {"steps_per_s": steps / dt, "steps_per_cpu_s": steps / dc, "ms_per_step": 1000 * dt / steps}
        env.close()
    field = grid.distance_field(episodes[0].goal_position)
    pts = np.stack([grid.cell_center(*free[i]) for i in rng.integers(len(free), size=5000)])
    t0, c0 = time.perf_counter(), time.process_time()
    for p in pts:
        grid.lookup(field, p)
    out["geodesic query (cached field)"] = {"queries_per_s": len(pts) / (time.perf_counter() - t0),
                                            "queries_per_cpu_s": len(pts) / (time.process_time() - c0)}
    t0 = time.perf_counter()
    grid.lookup_many(field, pts)
    out["geodesic query (batched)"] = {"queries_per_s": len(pts) / (time.perf_counter() - t0)}
    goals = [grid.cell_center(*free[i]) + [0.013, 0, 0.007] for i in rng.integers(len(free), size=20)]
    t0 = time.perf_counter()
    for g in goals:
        grid.distance_field(g)
    out["distance field build"] = {"fields_per_s": len(goals) / (time.perf_counter() - t0),
                                   "cells": int(grid.free.sum()), "resolution_m": grid.resolution}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.steps)))
        return
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    results = {}
    for threads in args.threads:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        if threads:
            env["LP_NUM_THREADS"] = str(threads)
        else:
            env.pop("LP_NUM_THREADS", None)
        proc = subprocess.run([sys.executable, __file__, "--child", "--steps", str(args.steps)], env=env,
                              capture_output=True, text=True, check=True)
        results["1 core" if threads == 1 else (f"{threads} threads" if threads else "mesa default")] = json.loads(
            proc.stdout.strip().splitlines()[-1])
    cols = list(results)
    rows = list(next(iter(results.values())))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f} on {os.cpu_count()} CPUs; 'per CPU-s' divides by this process's CPU time")
    print(f"{'measure':<32}" + "".join(f"{c + ' (wall)':>22}{c + ' (per CPU-s)':>24}" for c in cols))
    for row in rows:
        cells = []
        for c in cols:
            v = results[c][row]
            key = next(k for k in v if k.endswith("_per_s"))
            unit = key.split("_")[0] + "/s"
            cpu = next((v[k] for k in v if k.endswith("_per_cpu_s")), None)
            cells.append(f"{v[key]:>14.0f} {unit:<7}" + (f"{cpu:>16.0f} {unit:<7}" if cpu else " " * 24))
        print(f"{row:<32}" + "".join(cells))
    if len(cols) == 2:
        a, b = cols
        r = results[b]["224x224 rgb+depth"]["steps_per_s"] / results[a]["224x224 rgb+depth"]["steps_per_s"]
        print(f"224x224 steps/s ratio {b} / {a}: {r:.2f}")
    out = Path(__file__).resolve().parent / "results" / "bench_world.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "cpus": os.cpu_count(), "steps": args.steps,
                               "load_average": load, "compute": machine, "results": results}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
