"""Per-layer token budgets B_g = floor(ρ_g · B_total) of the GFM-KV memory (paper eq. 9).

A budget counts KV entries (tokens, per head) summed over the 24 global layers — "900K" is the
aggregate layer-token capacity, not a number of unique scene tokens. Special tokens count.

Layer proportions ρ (a `BudgetProfile`) come from the GHOST rule: for each global block g, the
cosine between its input and output tokens, averaged over calibration frames, gives
ρ = softmax(clip(1 − cos, 1e-6, 1) / T) with T = 0.5, so blocks that change their input more get
more memory. Two cosines are offered (`memory.calibration`):
- `per_token`: cosine of each token's input and output vectors over channels, mean over tokens
  (what GHOST's docstring describes);
- `per_channel`: cosine of each channel's input and output columns over the frame's tokens, mean over
  channels (what GHOST's code computes, because `F.cosine_similarity(..., dim=1)` runs on the token
  axis of its `[1, P, C]` tensors).
Built-in profiles: `ghost-vggt-1b` (the per-layer cosines GHOST published for VGGT-1B, measured with
the per-channel quirk on 7-Scenes) and `uniform`. Calibrated profiles are JSON files (`save`/`load`).

Budget presets `600K`, `800K`, `900K` (the paper's navigation budgets) and `1.2M` (GHOST and
InfiniteVGGT in Table IV) are defined for VGGT-1B at 518×392, i.e. 1041 tokens per frame. For any
other GFM or frame size a preset keeps the same number of frame-layer slots:
B_total = floor(preset · P / 1041) for P tokens per frame (so 900K holds ≈ 864.6 frame-layers, ≈ 36
frames per layer on average, whatever the frame size). An explicit integer total is used as given.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

REFERENCE_TOKENS_PER_FRAME = 1041  # VGGT-1B at 518×392: 37×28 patches + camera + 4 registers
BUDGET_PRESETS: dict[str, int] = {"600K": 600_000, "800K": 800_000, "900K": 900_000, "1.2M": 1_200_000}
GHOST_TEMPERATURE = 0.5
COSINE_KINDS = ("per_token", "per_channel")

# GHOST's published per-layer input/output cosines of VGGT-1B's 24 global blocks (configs/
# kv_budget_proportions_cosine.json of lokiniuniu/GHOST, rounded to 3 decimals in our notes).
GHOST_VGGT_1B_COSINES: tuple[float, ...] = (
    0.982, 0.976, 0.979, 0.975, 0.978, 0.963, 0.975, 0.973, 0.976, 0.950, 0.920, 0.771,
    0.797, 0.757, 0.614, 0.841, 0.880, 0.872, 0.942, 0.897, 0.928, 0.856, 0.926, 0.774,
)


def proportions_from_cosines(cosines: Sequence[float], temperature: float = GHOST_TEMPERATURE) -> tuple[float, ...]:
    """ρ = softmax(clip(1 − cos, 1e-6, 1) / T). `cosines: [L]` in [-1, 1]; returns L floats summing to 1."""
    if not cosines:
        raise ValueError("proportions_from_cosines: need at least one layer cosine")
    if temperature <= 0:
        raise ValueError(f"proportions_from_cosines: temperature must be > 0, got {temperature}")
    for c in cosines:
        if not math.isfinite(c):
            raise ValueError(f"proportions_from_cosines: cosines must be finite, got {list(cosines)}")
    importance = [min(max(1.0 - c, 1e-6), 1.0) / temperature for c in cosines]
    top = max(importance)
    weights = [math.exp(i - top) for i in importance]
    total = sum(weights)
    return tuple(w / total for w in weights)


@dataclass(frozen=True)
class BudgetProfile:
    """Layer proportions ρ_g (sum 1) and where they came from.

    `cosine`: "per_token" | "per_channel" for calibrated or published profiles, "uniform" otherwise.
    `cosines`: the per-layer cosines ρ was derived from (None for uniform).
    """

    name: str
    proportions: tuple[float, ...]
    cosine: str = "uniform"
    cosines: tuple[float, ...] | None = None
    temperature: float = GHOST_TEMPERATURE
    source: str = ""

    def __post_init__(self) -> None:
        if not self.proportions or any(p < 0 or not math.isfinite(p) for p in self.proportions):
            raise ValueError(f"BudgetProfile {self.name!r}: proportions must be non-negative and finite")
        if abs(sum(self.proportions) - 1.0) > 1e-6:
            raise ValueError(f"BudgetProfile {self.name!r}: proportions sum to {sum(self.proportions)}, not 1")
        if self.cosine not in (*COSINE_KINDS, "uniform"):
            raise ValueError(f"BudgetProfile {self.name!r}: cosine must be one of {COSINE_KINDS} or 'uniform'")
        if self.cosines is not None and len(self.cosines) != len(self.proportions):
            raise ValueError(f"BudgetProfile {self.name!r}: {len(self.cosines)} cosines for {len(self.proportions)} layers")

    @property
    def num_layers(self) -> int:
        return len(self.proportions)

    @classmethod
    def uniform(cls, num_layers: int = 24) -> BudgetProfile:
        return cls("uniform", tuple(1.0 / num_layers for _ in range(num_layers)))

    @classmethod
    def from_cosines(
        cls, name: str, cosines: Sequence[float], cosine: str, temperature: float = GHOST_TEMPERATURE, source: str = ""
    ) -> BudgetProfile:
        return cls(name, proportions_from_cosines(cosines, temperature), cosine, tuple(cosines), temperature, source)

    def layer_budgets(self, total: int) -> tuple[int, ...]:
        """B_g = floor(ρ_g · total) tokens per layer (per head)."""
        if total < 0:
            raise ValueError(f"BudgetProfile.layer_budgets: total must be >= 0, got {total}")
        return tuple(int(math.floor(p * total)) for p in self.proportions)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "proportions": list(self.proportions),
            "cosine": self.cosine,
            "cosines": None if self.cosines is None else list(self.cosines),
            "temperature": self.temperature,
            "source": self.source,
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> BudgetProfile:
        """Strict: unknown keys are an error."""
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); expected a budget profile from `adageovln calibrate-budget`") from exc
        allowed = {"name", "proportions", "cosine", "cosines", "temperature", "source"}
        if not isinstance(data, dict) or set(data) - allowed or "proportions" not in data:
            raise ValueError(f"{path}: a budget profile has keys {sorted(allowed)} (proportions required), got {data if not isinstance(data, dict) else sorted(data)}")
        cosines = data.get("cosines")
        return cls(
            name=data.get("name", Path(path).stem),
            proportions=tuple(float(p) for p in data["proportions"]),
            cosine=data.get("cosine", "uniform"),
            cosines=None if cosines is None else tuple(float(c) for c in cosines),
            temperature=float(data.get("temperature", GHOST_TEMPERATURE)),
            source=data.get("source", ""),
        )


def builtin_profile(name: str, num_layers: int = 24) -> BudgetProfile:
    if name == "uniform":
        return BudgetProfile.uniform(num_layers)
    if name == "ghost-vggt-1b":
        return BudgetProfile.from_cosines(
            "ghost-vggt-1b", GHOST_VGGT_1B_COSINES, "per_channel",
            source="GHOST (lokiniuniu/GHOST) published cosines, VGGT-1B, 13 7-Scenes sequences x 60 frames, 518x392",
        )
    raise KeyError(f"unknown budget profile {name!r}; choose 'ghost-vggt-1b', 'uniform' or a JSON file path")


BUILTIN_PROFILES = ("ghost-vggt-1b", "uniform")


def load_profile(name_or_path: str | Path, num_layers: int = 24) -> BudgetProfile:
    """A built-in profile by name, or a JSON profile file. Its layer count must equal `num_layers`."""
    key = str(name_or_path)
    if key in BUILTIN_PROFILES:
        profile = builtin_profile(key, num_layers)
    elif Path(key).is_file():
        profile = BudgetProfile.load(key)
    else:
        raise KeyError(f"unknown budget profile {key!r}: not one of {list(BUILTIN_PROFILES)} and not a file")
    if profile.num_layers != num_layers:
        raise ValueError(f"budget profile {profile.name!r} has {profile.num_layers} layers, the GFM has {num_layers}")
    return profile


def total_budget(budget: str | int, tokens_per_frame: int) -> int:
    """Aggregate layer-token budget for a GFM with `tokens_per_frame` tokens per frame.

    A preset name (`600K`, `800K`, `900K`, `1.2M`) is scaled by tokens_per_frame / 1041 (floor); an
    int (or a digit string) is taken as given.
    """
    if isinstance(budget, int):
        value = budget
    elif budget in BUDGET_PRESETS:
        return BUDGET_PRESETS[budget] * tokens_per_frame // REFERENCE_TOKENS_PER_FRAME
    elif isinstance(budget, str) and budget.isdigit():
        value = int(budget)
    else:
        raise KeyError(f"unknown budget {budget!r}; choose one of {list(BUDGET_PRESETS)} or an integer token count")
    if value < 0:
        raise ValueError(f"budget must be >= 0 tokens, got {value}")
    return value


@dataclass(frozen=True)
class LayerBudgets:
    """Token budget of every global layer (per head), and the aggregate it was split from."""

    per_layer: tuple[int, ...]
    total: int
    profile: str = "uniform"

    def __post_init__(self) -> None:
        if any(b < 0 for b in self.per_layer):
            raise ValueError(f"LayerBudgets: budgets must be >= 0, got {self.per_layer}")
        if sum(self.per_layer) > self.total:
            raise ValueError(f"LayerBudgets: layer budgets sum to {sum(self.per_layer)} > total {self.total}")

    def __len__(self) -> int:
        return len(self.per_layer)

    def __getitem__(self, g: int) -> int:
        return self.per_layer[g]

    @classmethod
    def from_profile(cls, profile: BudgetProfile, total: int) -> LayerBudgets:
        return cls(profile.layer_budgets(total), total, profile.name)

    @classmethod
    def coerce(cls, budgets: LayerBudgets | Sequence[int]) -> LayerBudgets:
        if isinstance(budgets, LayerBudgets):
            return budgets
        per_layer = tuple(int(b) for b in budgets)
        return cls(per_layer, sum(per_layer), "explicit")


def resolve_budgets(
    budget: str | int,
    tokens_per_frame: int,
    profile: str | Path | BudgetProfile = "ghost-vggt-1b",
    num_layers: int = 24,
) -> LayerBudgets:
    """The per-layer budgets for a budget preset or total and a profile name/path (see module doc)."""
    if not isinstance(profile, BudgetProfile):
        profile = load_profile(profile, num_layers)
    elif profile.num_layers != num_layers:
        raise ValueError(f"budget profile {profile.name!r} has {profile.num_layers} layers, the GFM has {num_layers}")
    return LayerBudgets.from_profile(profile, total_budget(budget, tokens_per_frame))


class BudgetSpec:
    """A policy's budget as configured, resolved against the stream's token layout on first use.

    `budgets`: `LayerBudgets`, explicit per-layer ints, a preset name (`900K`, ...) or an int total;
    a preset or total is split with `profile` (name or JSON path) once the tokens per frame and the
    number of layers are known (`resolve`).
    """

    def __init__(self, budgets: LayerBudgets | Sequence[int] | str | int, profile: str | Path | BudgetProfile = "ghost-vggt-1b") -> None:
        if isinstance(budgets, str):
            total_budget(budgets, REFERENCE_TOKENS_PER_FRAME)  # fail now on an unknown preset name
        elif not isinstance(budgets, (int, LayerBudgets)):
            budgets = LayerBudgets.coerce(budgets)
        self.budgets = budgets
        self.profile = profile
        self._cache: dict[tuple[int, int], LayerBudgets] = {}

    def resolve(self, tokens_per_frame: int, num_layers: int) -> LayerBudgets:
        key = (tokens_per_frame, num_layers)
        if key not in self._cache:
            if isinstance(self.budgets, LayerBudgets):
                resolved = self.budgets
            else:
                resolved = resolve_budgets(self.budgets, tokens_per_frame, self.profile, num_layers)
            if len(resolved) != num_layers:
                raise ValueError(f"budgets have {len(resolved)} layers, the memory has {num_layers}")
            self._cache[key] = resolved
        return self._cache[key]
