"""The one typed strict loader behind every config (`adageovln.config.config_from_dict`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from adageovln.config import config_from_dict, load_config
from adageovln.errors import ConfigError
from adageovln.fusion import FusionConfig
from adageovln.policy.config import PolicyConfig


@dataclass
class Inner:
    depth: int = 2


@dataclass
class Outer:
    name: str
    rate: float = 0.5
    flag: bool = False
    size: tuple[int, int] = (4, 4)
    limit: int | None = None
    names: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        if self.rate < 0:
            raise ValueError(f"rate must be >= 0, got {self.rate}")


def test_values_are_checked_against_the_annotation_and_converted():
    built = config_from_dict(Outer, {"name": "a", "rate": 1, "size": [2, 3], "limit": None, "names": ["x"],
                                     "inner": {"depth": 5}})
    assert built == Outer("a", 1.0, False, (2, 3), None, ["x"], Inner(5)) and isinstance(built.rate, float)


@pytest.mark.parametrize(("data", "message"), [
    ({"name": "a", "rate": "fast"}, "run.json: rate: expected a number, got 'fast'"),
    ({"name": "a", "flag": "yes"}, "flag: expected true or false, got 'yes'"),
    ({"name": "a", "limit": True}, "limit: expected an integer or null, got True"),
    ({"name": "a", "size": [1, 2, 3]}, "size: expected a list of 2 values, got 3"),
    ({"name": "a", "size": [1, "2"]}, "size[1]: expected an integer"),
    ({"name": "a", "names": "x"}, "names: expected a list"),
    ({"name": "a", "inner": {"depth": 2.5}}, "inner.depth: expected an integer, got 2.5"),
    ({"name": "a", "inner": {"dept": 2}}, "inner.dept: unknown key 'dept' (did you mean 'depth'?)"),
    ({"rate": 1.0}, "Outer needs the field(s) ['name']"),
    ({"name": "a", "rate": -1.0}, "run.json: rate must be >= 0, got -1.0"),
    ([1, 2], "run.json: expected a JSON object of Outer fields, got a list"),
])
def test_every_bad_value_is_one_config_error_naming_the_field(data, message):
    with pytest.raises(ConfigError) as info:
        config_from_dict(Outer, data, "run.json")
    assert message in str(info.value)
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)  # what callers caught before


def test_policy_and_fusion_configs_go_through_it(tmp_path):
    with pytest.raises(ConfigError, match="hidden_size: expected an integer, got 'two hundred'"):
        FusionConfig.from_dict({"feature_dim": 64, "hidden_size": "two hundred"})
    fusion = {"feature_dim": 64, "hidden_size": 64}
    with pytest.raises(ConfigError, match="gfm_included: expected true or false"):
        PolicyConfig.from_dict({"vlm_preset": "tiny", "vlm": {}, "fusion": fusion, "gfm_included": "yes"})
    with pytest.raises(ConfigError, match=r"vlm.text_config.num_hidden_layers must be a positive integer, got -3"):
        PolicyConfig.from_dict({"vlm_preset": "tiny", "vlm": {"text_config": {"num_hidden_layers": -3}}, "fusion": fusion})
    path = tmp_path / "fusion.json"
    path.write_text(json.dumps({**fusion, "mapping": [[23, 2]]}))
    assert load_config(FusionConfig, path).sites == ((23, 2),)
    path.write_text("{")
    with pytest.raises(ConfigError, match="fusion.json: not valid JSON"):
        load_config(FusionConfig, path)
