"""buffer.methods: a grid's method names as typed buffer presets, the same table for the flags a run starts with
and for the name the report gives a saved run."""

import itertools

import pytest

from apps.train_drone import DroneTrainConfig
from buffer.methods import TAGS, method_config, method_flags, method_of, method_settings
from learn.config import parse_cli, to_dict


def every_method() -> list[str]:
    """Each strategy alone and with every applicable tag, and two tags together (in the table's order)."""
    out = []
    for buffer in ("none", "random", "obs", "cl", "terminal", "value"):
        tags = [t.name for t in TAGS if buffer in t.applies_to]
        out.append(buffer)
        out += [f"{buffer}+{t}" for t in tags]
        out += [f"{buffer}+{a}+{b}" for a, b in itertools.combinations(tags, 2)]
    return out


@pytest.mark.parametrize("method", every_method())
def test_a_methods_flags_start_a_run_that_the_report_names_the_same(method):
    cfg = parse_cli(DroneTrainConfig, ["--device", "cpu", *method_flags(method)])
    assert method_of(to_dict(cfg)["isb"]) == method
    for name, value in method_settings(method).items():
        assert getattr(cfg.isb, name) == value == getattr(method_config(method), name)


def test_the_presets_are_typed_settings_and_bad_names_are_one_line_errors():
    assert method_settings("random+gate+ramp") == {
        "buffer": "random",
        "isb_min_visited": 16384,
        "isb_prob_ramp": 200,
    }
    assert method_flags("cl+argpartition") == ["--buffer", "cl", "--cl-authors-argpartition"]
    assert method_of({"buffer": "cl"}) == "cl"  # a saved config without the ablation fields: their defaults
    assert method_of({"buffer": "none", "isb_min_visited": 16384}) == "none"  # no ISB, no remedy to name
    bad_methods = {
        "ppo": "buffer must be one of",
        "random+argpartition": "inapplicable tag 'argpartition'",
        "obs+nope": "unknown or inapplicable tag 'nope'",
    }
    for bad, why in bad_methods.items():
        with pytest.raises(ValueError, match=why):
            method_settings(bad)
