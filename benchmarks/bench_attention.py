"""Global attention of one streaming step over a long KV memory: SDPA vs the blocked kernel vs the
matmul peak, side by side in one run.

Shapes of VGGT-1B at 518×392: 1041 tokens per frame (queries), 16 heads × 64 dims, keys = the
frame itself + N cached frames (N = 48: 51,009 keys). Both kernels get the same random q/k/v (no
mask: the streaming step attends to every retained key; the masked path is covered by the tests).
FLOPs = 4·H·Nq·Nk·d (two matmuls). The matmul peak of each dtype is a 2048³ matmul measured
before and after the attention timings. The exp bound is what the exponentials alone allow:
one exp per score, at the measured fp32 `exp` rate, against the 4·d FLOPs of matmul per score.

    python benchmarks/bench_attention.py                             # N = 0, 8, 24, 48, fp32 + bf16, 16 heads
    python benchmarks/bench_attention.py --history 48 --heads 4 --threads 1

Writes benchmarks/results/attention.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from functools import partial
from pathlib import Path

import torch
import torch.nn.functional as F

from adageovln.compute import format_machine, machine_report, matmul_gflops, torch_dtype
from adageovln.geometry.attention import blocked_attention

TOKENS_PER_FRAME = 1041  # VGGT-1B at 518×392: 1 camera + 4 registers + 37×28 patches
HEAD_DIM = 64


def timed(fn, reps: int) -> float:
    fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def exp_rate(elements: int = 1041 * 4096) -> float:
    """fp32 `exp` rate of this process, G elements/s."""
    x = torch.randn(elements)
    return elements / timed(lambda: torch.exp(x), 5) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--history", nargs="+", type=int, default=[0, 8, 24, 48], help="cached frames N")
    parser.add_argument("--heads", type=int, default=16, help="heads timed (time is linear in heads; 16 = VGGT-1B)")
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--block", type=int, default=4096)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", default="benchmarks/results/attention.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    exp_g = exp_rate()
    rows = []
    for name in args.dtypes:
        dtype = torch_dtype(name)
        peak_before = matmul_gflops(dtype)
        gen = torch.Generator().manual_seed(0)
        for n in args.history:
            nk = (n + 1) * TOKENS_PER_FRAME
            q = torch.randn(1, args.heads, TOKENS_PER_FRAME, HEAD_DIM, generator=gen).to(dtype)
            k = torch.randn(1, args.heads, nk, HEAD_DIM, generator=gen).to(dtype)
            v = torch.randn(1, args.heads, nk, HEAD_DIM, generator=gen).to(dtype)
            gflop = 4 * args.heads * TOKENS_PER_FRAME * nk * HEAD_DIM / 1e9
            sdpa_s = timed(partial(F.scaled_dot_product_attention, q, k, v), args.reps)
            blocked_s = timed(partial(blocked_attention, q, k, v, block=args.block), args.reps)
            diff = float((blocked_attention(q, k, v, block=args.block).float() - F.scaled_dot_product_attention(q, k, v).float()).abs().max())
            rows.append({"dtype": name, "history_frames": n, "keys": nk, "heads": args.heads, "gflop": gflop,
                         "sdpa_s": sdpa_s, "blocked_s": blocked_s, "sdpa_gflops": gflop / sdpa_s,
                         "blocked_gflops": gflop / blocked_s, "max_abs_diff": diff})
            print(f"  {name} N={n}: SDPA {sdpa_s:.3f} s, blocked {blocked_s:.3f} s", flush=True)
        peak = statistics.median([peak_before, matmul_gflops(dtype)])
        for row in rows:
            if row["dtype"] == name:
                row["matmul_peak_gflops"] = peak
                row["sdpa_peak_fraction"] = row["sdpa_gflops"] / peak
                row["blocked_peak_fraction"] = row["blocked_gflops"] / peak
                row["exp_bound_peak_fraction"] = min(1.0, 4 * HEAD_DIM * exp_g / peak)
    print(f"\nglobal attention, {TOKENS_PER_FRAME} queries × (N+1)·{TOKENS_PER_FRAME} keys, {args.heads} heads × {HEAD_DIM}, "
          f"{args.threads} threads, block {args.block}; fp32 exp {exp_g:.2f} G/s")
    header = (f"{'dtype':>5} {'N':>3} {'keys':>7} {'SDPA s':>8} {'GF/s':>6} {'% peak':>6} {'blocked s':>9} {'GF/s':>6} "
              f"{'% peak':>6} {'blocked/SDPA':>12} {'peak GF/s':>9} {'exp bound':>9} {'max |diff|':>10}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['dtype']:>5} {r['history_frames']:>3} {r['keys']:>7} {r['sdpa_s']:>8.3f} {r['sdpa_gflops']:>6.0f} "
              f"{100 * r['sdpa_peak_fraction']:>5.1f}% {r['blocked_s']:>9.3f} {r['blocked_gflops']:>6.0f} "
              f"{100 * r['blocked_peak_fraction']:>5.1f}% {r['blocked_s'] / r['sdpa_s']:>11.2f}x "
              f"{r['matmul_peak_gflops']:>9.0f} {100 * r['exp_bound_peak_fraction']:>8.0f}% {r['max_abs_diff']:>10.2e}")
    print("exp bound: the % of the matmul peak the fp32 exponentials alone would allow (one exp per score).")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "threads": args.threads, "block": args.block,
                               "exp_gelems_per_s": exp_g, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
