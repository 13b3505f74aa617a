"""The policy server over loopback: per-step round trip and its split, throughput with 1/2/4
concurrent clients, and the server's overhead versus calling the Agent in-process (a ratio).

1. Overhead: one in-process Agent and one served session run the same frames in lockstep (step t
   in-process, then step t over the socket), so machine noise falls on both alike. The served
   session must give the same actions (same weights, same thread count). The ratio is the mean
   client-side step time (encode + round trip) over the mean in-process `act` time.
2. Throughput: 1, 2 and 4 clients, each a thread with its own session and episode of `--steps`
   steps, all started together; steps/s over all clients, mean round trip and queueing time.

Frames are synthetic camera images (`--frame-size`, default 480x640) encoded as `--format`
(png: lossless, jpeg: what a robot on Wi-Fi would send, raw: typed binary). The model is
`--checkpoint DIR` (e.g. the shipped small checkpoint), else a random policy of `--preset`
(same architecture and cost as the trained one).

    python benchmarks/bench_serving.py --preset small --steps 20
    python benchmarks/bench_serving.py --checkpoint runs/small --format jpeg

Writes benchmarks/results/serving.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch
from adageovln_client import PolicyClient, encode_image
from bench_policy import observations  # the same synthetic frames; this script's folder is on sys.path

from adageovln.compute import format_machine, machine_report
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.serving import PolicyServer, ServerConfig, ServerThread

INSTRUCTIONS = (
    "Walk out of the bedroom, turn left into the hallway and stop next to the kitchen table.",
    "Go past the sofa, turn right at the plant and wait at the front door.",
    "Exit the bathroom, walk down the corridor and stop in front of the bookshelf.",
    "Turn around, go through the doorway on your left and stop by the window.",
)
SPLIT = ("encode_s", "decode_s", "queue_s", "gfm_s", "retention_s", "vlm_s", "server_s", "round_trip_s")




def timed_step(client: PolicyClient, frame: np.ndarray, fmt: str) -> tuple[list[int], dict]:
    start = time.perf_counter()
    encoded = encode_image(frame, fmt)
    encode_s = time.perf_counter() - start
    result = client.step(encoded, image_format=fmt)
    return result.actions, {**result.latency, "encode_s": encode_s, "client_step_s": time.perf_counter() - start}


def mean_ms(rows: list[dict], key: str) -> float:
    return 1e3 * statistics.mean(r[key] for r in rows)


def overhead(policy, url: str, frames, fmt: str) -> dict:
    agent = Agent(policy)
    agent.reset(INSTRUCTIONS[0])
    in_process, served, same = [], [], True
    with PolicyClient.connect(url, timeout=300) as client:
        client.reset(INSTRUCTIONS[0])
        for frame in frames:
            start = time.perf_counter()
            actions = agent.act(frame)
            in_process.append(time.perf_counter() - start)
            served_actions, latency = timed_step(client, frame, fmt)
            served.append(latency)
            same &= served_actions == actions
    return {
        "steps": len(frames),
        "in_process_step_ms": 1e3 * statistics.mean(in_process),
        "served_step_ms": mean_ms(served, "client_step_s"),
        "ratio_served_over_in_process": statistics.mean(r["client_step_s"] for r in served) / statistics.mean(in_process),
        "split_ms": {k: mean_ms(served, k) for k in SPLIT},
        "same_actions": same,
        "per_step": served,
    }


def throughput(url: str, frames, fmt: str, clients: int) -> dict:
    barrier = threading.Barrier(clients + 1)
    rows: list[list[dict]] = [[] for _ in range(clients)]
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            with PolicyClient.connect(url, timeout=600) as client:
                client.reset(INSTRUCTIONS[i % len(INSTRUCTIONS)])
                barrier.wait()
                for frame in frames:
                    rows[i].append(timed_step(client, frame, fmt)[1])
        except BaseException as exc:  # reported below
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    if errors:
        raise errors[0]
    flat = [r for per_client in rows for r in per_client]
    return {
        "clients": clients,
        "steps_per_client": len(frames),
        "wall_s": wall,
        "steps_per_s": len(flat) / wall,
        "round_trip_ms": mean_ms(flat, "round_trip_s"),
        "queue_ms": mean_ms(flat, "queue_s"),
        "inference_ms": mean_ms(flat, "inference_s"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--preset", default="small", choices=["tiny", "small"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--clients", type=int, nargs="*", default=[1, 2, 4])
    parser.add_argument("--format", default="png", choices=["raw", "png", "jpeg"])
    parser.add_argument("--frame-size", default="480x640", help="HxW of the camera frames")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/serving.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    height, width = (int(v) for v in args.frame_size.lower().split("x"))
    torch.manual_seed(0)
    if args.checkpoint is not None:
        policy, model = AdaGeoVLNPolicy.from_pretrained(args.checkpoint), str(args.checkpoint)
    else:
        policy, model = AdaGeoVLNPolicy.from_preset(args.preset, fusion={"scale_init": 1.0}), f"random {args.preset}"
    policy.eval()
    frames = observations(args.steps, height, width)
    config = ServerConfig(port=0, torch_threads=args.threads, max_sessions=max(args.clients) + 1)
    report = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "compute": machine,
        "threads": args.threads,
        "model": model,
        "format": args.format,
        "frame_size": [height, width],
        "frame_bytes": {fmt: len(encode_image(frames[0], fmt)["data"]) if fmt != "raw" else frames[0].nbytes
                        for fmt in ("raw", "png", "jpeg")},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with ServerThread(PolicyServer(policy, config, name=model)) as running:
        print(f"{model}, {args.threads} threads, {args.steps} steps, {height}x{width} {args.format} frames "
              f"({report['frame_bytes'][args.format]} bytes)")
        row = overhead(policy, running.url, frames, args.format)
        report["overhead"] = row
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        print(f"in-process step {row['in_process_step_ms']:.1f} ms | served step {row['served_step_ms']:.1f} ms | "
              f"ratio served / in-process {row['ratio_served_over_in_process']:.3f} | same actions {row['same_actions']}")
        print("served split (ms): " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in row["split_ms"].items()))
        print(f"{'clients':>7s} {'steps/s':>8s} {'round trip ms':>14s} {'queue ms':>9s} {'inference ms':>13s}")
        report["throughput"] = []
        for n in args.clients:
            t = throughput(running.url, frames, args.format, n)
            report["throughput"].append(t)
            args.out.write_text(json.dumps(report, indent=1) + "\n")
            print(f"{n:7d} {t['steps_per_s']:8.2f} {t['round_trip_ms']:14.1f} {t['queue_ms']:9.1f} {t['inference_ms']:13.1f}",
                  flush=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
