"""Memory and time of loading a VGGT-1B checkpoint in the official float32 layout as bf16.

Writes a random VGGT-1B (track head aside) in the official format — `model.safetensors` and a
plain-state-dict `model.pt`, both float32 — to a scratch folder, then loads each in a fresh
process with `VGGT.from_pretrained(..., dtype=torch.bfloat16)` while a thread samples the
process's anonymous resident memory (RssAnon: heap, not the page cache of the file). The peak is
compared with the bf16 model's own bytes and with a float32 copy of the model.

    python benchmarks/bench_checkpoint_load.py --scratch /tmp/vggt1b   # needs ~10 GB of disk

Writes benchmarks/results/checkpoint_load.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from adageovln.compute import format_machine, machine_report

CHILD = r"""
import json, sys, threading, time
from pathlib import Path
import torch

def anon():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) * 1024
    return 0

from adageovln.geometry import VGGT
base = anon()
peak = [base]
stop = threading.Event()
def sample():
    while not stop.is_set():
        peak[0] = max(peak[0], anon())
        time.sleep(0.005)
thread = threading.Thread(target=sample, daemon=True)
thread.start()
start = time.perf_counter()
model = VGGT.from_pretrained(sys.argv[1], dtype=torch.bfloat16)
seconds = time.perf_counter() - start
stop.set(); thread.join()
model_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
print(json.dumps({"seconds": seconds, "peak_anon_increase": max(peak[0], anon()) - base, "model_bytes": model_bytes}))
"""


def write_checkpoints(scratch: Path) -> None:
    import torch
    from safetensors.torch import save_file

    from adageovln.geometry import VGGT

    model = VGGT.random("vggt-1b", torch.bfloat16)
    state = {k: v.float().contiguous() for k, v in model.state_dict().items()}
    del model
    (scratch / "safetensors").mkdir(parents=True, exist_ok=True)
    (scratch / "pt").mkdir(parents=True, exist_ok=True)
    save_file(state, str(scratch / "safetensors" / "model.safetensors"))
    torch.save(state, scratch / "pt" / "model.pt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scratch", required=True, help="folder for the ~9.5 GB of checkpoints (deleted afterwards unless --keep)")
    parser.add_argument("--keep", action="store_true")
    parser.add_argument("--out", default="benchmarks/results/checkpoint_load.json")
    args = parser.parse_args()
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    scratch = Path(args.scratch)
    if not (scratch / "pt" / "model.pt").exists():
        write_checkpoints(scratch)
    rows = {}
    for kind in ("safetensors", "pt"):
        done = subprocess.run([sys.executable, "-c", CHILD, str(scratch / kind)], capture_output=True, text=True, check=True)
        rows[kind] = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"{'format':>12} {'load s':>7} {'peak heap GB':>12} {'bf16 model GB':>13} {'ratio':>6} {'fp32 copy GB':>12}")
    for kind, row in rows.items():
        ratio = row["peak_anon_increase"] / row["model_bytes"]
        print(
            f"{kind:>12} {row['seconds']:>7.1f} {row['peak_anon_increase'] / 1e9:>12.2f} "
            f"{row['model_bytes'] / 1e9:>13.2f} {ratio:>6.2f} {2 * row['model_bytes'] / 1e9:>12.2f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, **rows}, indent=2))
    print(f"wrote {out}")
    if not args.keep:
        for kind, name in (("safetensors", "model.safetensors"), ("pt", "model.pt")):
            (scratch / kind / name).unlink(missing_ok=True)


if __name__ == "__main__":
    main()
