"""The client in a fresh virtualenv without torch, against `adageovln serve` started from the CLI.

Slow and needs the four client dependencies from a package index (or from a local wheel folder
named by ADAGEOVLN_CLIENT_WHEELHOUSE, installed with --no-index; it must also hold setuptools
for the build): runs only when
ADAGEOVLN_CLIENT_VENV_TEST=1.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import venv
from pathlib import Path

import numpy as np
import pytest
import torch

from adageovln.policy import AdaGeoVLNPolicy, Agent

ROOT = Path(__file__).resolve().parents[1]
INSTRUCTION = "Turn left at the kitchen and stop next to the fridge."

pytestmark = pytest.mark.skipif(
    os.environ.get("ADAGEOVLN_CLIENT_VENV_TEST") != "1",
    reason="creates a virtualenv and installs packages; set ADAGEOVLN_CLIENT_VENV_TEST=1",
)


def _start_server(checkpoint: Path, api_key: str) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT / "packages/adageovln-client/src")]),
           "ADAGEOVLN_API_KEY": api_key}
    process = subprocess.Popen(
        [sys.executable, "-m", "adageovln.cli", "serve", "--checkpoint", str(checkpoint), "--port", "0", "--threads", "1"],
        env=env, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if match := re.search(r"serving on (ws://\S+)", line):
            return process, match.group(1)
        if process.poll() is not None:
            break
    process.kill()
    raise RuntimeError(f"the serve command did not start: {process.stderr.read()}")


def test_the_client_installs_and_runs_in_a_virtualenv_without_torch(tmp_path):
    torch.manual_seed(0)
    checkpoint = tmp_path / "policy"
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0})
    policy.save_pretrained(checkpoint)
    rng = np.random.default_rng(7)
    frames = [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(3)]
    np.save(tmp_path / "frames.npy", np.stack(frames))
    torch.set_num_threads(1)
    agent = Agent(AdaGeoVLNPolicy.from_pretrained(checkpoint))
    agent.reset(INSTRUCTION)
    expected = [agent.act(f) for f in frames]

    source = tmp_path / "client"  # a copy: pip builds in the source folder
    shutil.copytree(ROOT / "packages/adageovln-client", source, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True, system_site_packages=False)
    python = env_dir / "bin" / "python"
    install = [str(python), "-m", "pip", "install", "--quiet", str(source)]
    if wheelhouse := os.environ.get("ADAGEOVLN_CLIENT_WHEELHOUSE"):
        install += ["--no-index", "--find-links", wheelhouse]
    subprocess.run(install, check=True, timeout=600)
    clean_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    no_torch = subprocess.run([str(python), "-c", "import torch"], env=clean_env, capture_output=True, timeout=60, check=False)
    assert no_torch.returncode != 0 and b"No module named 'torch'" in no_torch.stderr

    process, url = _start_server(checkpoint, api_key="venv-key")
    try:
        script = f"""
import numpy as np
from adageovln_client import PolicyClient
frames = np.load({str(tmp_path / 'frames.npy')!r})
with PolicyClient.connect({url!r}, api_key="venv-key", timeout=60) as client:
    assert client.metadata["model"]["name"] == "policy", client.metadata
    client.reset({INSTRUCTION!r})
    print([client.step(f).actions for f in frames])
"""
        out = subprocess.run([str(python), "-c", script], env=clean_env, capture_output=True, text=True, timeout=300,
                             cwd=tmp_path, check=False)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == str(expected)
    finally:
        process.terminate()
        process.wait(30)
