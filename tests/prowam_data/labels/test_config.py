"""Label config TOML: per-task overrides, and a clear message for each malformed file."""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_data.labels import LabelConfigError, load_label_config

REPO = Path(__file__).resolve().parents[3]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "labels.toml"
    p.write_text(text)
    return p


def test_sample_label_config() -> None:
    cfg = load_label_config(REPO / "sample_data" / "labels.toml")
    assert cfg.robot.name == "panda"
    gates = cfg.gates_for("pick up the red cube and place it on the green plate")
    assert gates.expected_grasps == 1 and gates.d_pre == 20
    assert cfg.gates_for("wave hello").expected_grasps is None


def test_task_overrides_apply_in_order(tmp_path: Path) -> None:
    cfg = load_label_config(
        write(
            tmp_path,
            """
[gates]
d_pre = 15
[[task]]
match = "place"
height_band_m = [0.0, 0.05]
[[task]]
match = "place .* plate"
d_pre = 5
""",
        )
    )
    assert cfg.gates_for("place it on the plate").d_pre == 5
    assert cfg.gates_for("place it on the plate").height_band_m == (0.0, 0.05)
    assert cfg.gates_for("place it in the box").d_pre == 15
    assert cfg.gates_for("open the door").height_band_m is None


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[gates]\nd_pre = -1\n", r"\[gates\] d_pre = -1 and d_post = 20 must be >= 0"),
        ("[gates]\nd_prex = 3\n", "unknown key d_prex in \\[gates\\]"),
        ('[gates]\nd_pre = "20"\n', "d_pre = '20' should be int"),
        ("[gates]\nheight_band_m = [0.1]\n", "should be a list of 2 int or float"),
        ("[[task]]\nd_pre = 3\n", "needs match"),
        ('[[task]]\nmatch = "(("\n', "is not a regular expression"),
        ('[[task]]\nmatch = "x"\nmotion = "sometimes"\n', "motion = 'sometimes'"),
        ("[robot]\nname = 3\n", "name = 3 should be str"),
        ("[arms]\n", "unknown key arms in \\[top level\\]"),
        ("nope = [", "not valid TOML"),
    ],
)
def test_bad_label_configs(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(LabelConfigError, match=match) as info:
        load_label_config(write(tmp_path, text))
    assert str(tmp_path / "labels.toml") in str(info.value)
