"""Per-layer budgets: GHOST's published profile, floor split, presets and their scaling, JSON."""

import json

import pytest

from adageovln.memory.budgets import (
    BUDGET_PRESETS,
    GHOST_VGGT_1B_COSINES,
    BudgetProfile,
    BudgetSpec,
    LayerBudgets,
    builtin_profile,
    load_profile,
    proportions_from_cosines,
    resolve_budgets,
    total_budget,
)


def test_ghost_profile_reproduces_published_budgets_within_cosine_rounding():
    # GHOST reports 41,299 tokens for layer 0 and 86,156 for layer 14 at 1.2M; our cosines are rounded
    # to 3 decimals, which moves a budget by well under 0.2%.
    budgets = builtin_profile("ghost-vggt-1b").layer_budgets(1_200_000)
    assert budgets[0] == pytest.approx(41_299, rel=2e-3)
    assert budgets[14] == pytest.approx(86_156, rel=2e-3)
    assert max(range(24), key=budgets.__getitem__) == 14
    assert min(range(24), key=budgets.__getitem__) == 0


def test_floor_split_sums_to_at_most_total_and_within_one_per_layer():
    profile = builtin_profile("ghost-vggt-1b")
    for total in (600_000, 900_000, 1_234_567):
        b = profile.layer_budgets(total)
        assert total - 24 < sum(b) <= total
        for g in range(24):
            assert b[g] == int(profile.proportions[g] * total)


def test_proportions_follow_the_softmax_rule():
    rho = proportions_from_cosines([1.0, 0.5])
    # importance clip(1 - cos) = (1e-6, 0.5) over T = 0.5 → weights e^(2e-6), e^1
    assert rho[1] / rho[0] == pytest.approx(2.718281828 / 1.000002, rel=1e-6)
    assert sum(rho) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="finite"):
        proportions_from_cosines([0.5, float("nan")])


def test_presets_scale_with_tokens_per_frame():
    assert total_budget("900K", 1041) == 900_000
    assert total_budget("900K", 261) == 900_000 * 261 // 1041
    assert total_budget(12345, 261) == 12345
    assert total_budget("5000", 261) == 5000
    with pytest.raises(KeyError, match="900K"):
        total_budget("900k-ish", 1041)
    assert set(BUDGET_PRESETS) == {"600K", "800K", "900K", "1.2M"}


def test_profile_json_round_trip_and_strict_loading(tmp_path):
    profile = BudgetProfile.from_cosines("calibrated", [0.9, 0.8, 0.7], "per_token", source="test")
    path = tmp_path / "p.json"
    profile.save(path)
    assert BudgetProfile.load(path) == profile
    assert load_profile(path, num_layers=3) == profile
    with pytest.raises(ValueError, match="layers"):
        load_profile(path, num_layers=24)
    data = json.loads(path.read_text())
    data["proportion"] = data.pop("proportions")
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="keys"):
        BudgetProfile.load(path)


def test_uniform_fallback_and_unknown_profile():
    b = resolve_budgets("900K", 1041, "uniform")
    assert b.per_layer == (37_500,) * 24 and b.total == 900_000
    with pytest.raises(KeyError, match="ghost-vggt-1b"):
        load_profile("no-such-profile")


def test_budget_spec_resolves_presets_and_explicit_budgets():
    assert BudgetSpec("1.2M").resolve(1041, 24).total == 1_200_000
    assert BudgetSpec([5, 6]).resolve(7, 2) == LayerBudgets((5, 6), 11, "explicit")
    with pytest.raises(ValueError, match="layers"):
        BudgetSpec([5, 6]).resolve(7, 3)
    with pytest.raises(KeyError):
        BudgetSpec("lots")
    assert len(GHOST_VGGT_1B_COSINES) == 24
