"""Budget calibration: both cosines, the hooks on the global blocks, the CLI commands."""

import json
import math

import pytest
import torch

from adageovln.cli import main
from adageovln.geometry import VGGT, GeometryStream
from adageovln.memory import load_profile
from adageovln.memory.calibration import (
    calibrate_profile,
    measure_layer_cosines,
    per_channel_cosine,
    per_token_cosine,
)


def test_the_two_cosines_differ_as_defined():
    x_in = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # [1, P=2, C=2]
    x_out = torch.tensor([[[6.0, 0.0], [5.0, 1.0]]])
    assert per_token_cosine(x_in, x_out) == pytest.approx((1 + 1 / math.sqrt(26)) / 2)
    assert per_channel_cosine(x_in, x_out) == pytest.approx((6 / math.sqrt(61) + 1) / 2)
    assert per_token_cosine(x_in, x_in) == pytest.approx(1.0)


@pytest.fixture()
def tiny():
    torch.manual_seed(0)
    return VGGT.from_preset("tiny").eval()


def streamed(model):
    """(global blocks, stream factory) of `model`, what `memory.calibration` measures through."""
    return model.aggregator.global_blocks, lambda: GeometryStream(model, depths=(), heads=())


def frames(n, seed):
    return list(torch.rand(n, 3, 28, 42, generator=torch.Generator().manual_seed(seed)))


def test_identity_blocks_give_cosine_one_and_uniform_budgets(tiny):
    with torch.no_grad():
        for block in tiny.aggregator.global_blocks:
            block.ls1.gamma.zero_()
            block.ls2.gamma.zero_()
        tiny.aggregator.global_blocks[5].ls2.gamma.fill_(50.0)  # only block 5 changes its input
    profile, cosines = calibrate_profile(*streamed(tiny), [frames(3, 0), frames(2, 1)], "t", max_frames=2)
    assert cosines.frames == 4
    for g in range(24):
        if g != 5:
            assert cosines.per_token[g] == pytest.approx(1.0, abs=1e-6)
            assert cosines.per_channel[g] == pytest.approx(1.0, abs=1e-6)
    assert cosines.per_channel[5] < 0.99 and cosines.per_token[5] < 0.99
    assert max(range(24), key=profile.proportions.__getitem__) == 5
    others = [p for g, p in enumerate(profile.proportions) if g != 5]
    assert max(others) - min(others) < 1e-9
    assert sum(profile.proportions) == pytest.approx(1.0)


def test_no_frames_is_an_error(tiny):
    with pytest.raises(ValueError, match="no calibration frames"):
        measure_layer_cosines(*streamed(tiny), [[]])


def test_hooks_are_removed(tiny):
    measure_layer_cosines(*streamed(tiny), [frames(1, 0)])
    assert all(not b._forward_hooks and not b._forward_pre_hooks for b in tiny.aggregator.global_blocks)


def test_calibrate_budget_command_writes_a_loadable_profile(tmp_path, capsys):
    from PIL import Image

    for seq in ("a", "b"):
        (tmp_path / "img" / seq).mkdir(parents=True)
        for i in range(2):
            pixels = (torch.rand(30, 40, 3) * 255).to(torch.uint8).numpy()
            Image.fromarray(pixels).save(tmp_path / "img" / seq / f"{i:03d}.png")
    out = tmp_path / "tiny.json"
    assert main(["calibrate-budget", "--preset", "tiny", "--images", str(tmp_path / "img"), "--size", "42x28",
                 "--cosine", "per_token", "--out", str(out)]) == 0
    profile = load_profile(out, num_layers=24)
    assert profile.cosine == "per_token" and profile.name == "tiny" and "4 frames" in profile.source
    assert "wrote" in capsys.readouterr().out


def test_memory_command_prints_the_prediction(capsys):
    assert main(["memory", "--preset", "vggt-1b", "--size", "518x392", "--steps", "100", "--json",
                 "--strategies", "navigation", "start_recent_8+48"]) == 0
    data = json.loads(capsys.readouterr().out)
    rows = {r["strategy"]: r for r in data["rows"]}
    assert data["tokens_per_frame"] == 1041 and data["bytes_per_token_layer"] == 4096
    assert rows["start_recent_8+48"]["final_mb"] == pytest.approx(56 * 1041 * 24 * 4096 / 1e6)
    assert rows["navigation"]["final_mb"] <= 900_000 * 4096 / 1e6
    with pytest.raises(SystemExit):
        main(["memory", "--size", "500x392"])


def test_calibrate_budget_on_the_built_in_world(tmp_path):
    from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world

    world = tmp_path / "world"
    build_world(world, WorldBuildConfig(train_houses=1, val_unseen_houses=1, r2r_paths=SplitSizes(2, 1, 1),
                                        rxr_paths=SplitSizes(1, 1, 1), r2r_instructions_per_path=1), progress=False)
    out = tmp_path / "world.json"
    assert main(["calibrate-budget", "--preset", "tiny", "--world", str(world), "--episodes", "2", "--max-frames", "3",
                 "--size", "42x42", "--out", str(out)]) == 0
    profile = load_profile(out, num_layers=24)
    assert "6 frames" in profile.source and "oracle rollouts" in profile.source
    assert profile.cosine == "per_channel"
