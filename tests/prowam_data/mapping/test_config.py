"""Mapping files: the sample mapping loads, and each malformed file fails with a clear message."""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_data.mapping import FieldSelector, MappingError, load_mapping

REPO = Path(__file__).resolve().parents[3]

BASE = """
[dataset]
fps = 10
[task]
source = "fixed"
text = "do it"
[features."observation.state"]
topic = "/joint_states"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


def test_sample_mapping_loads() -> None:
    m = load_mapping(REPO / "sample_data" / "mapping.toml")
    assert m.fps == 15
    assert m.task.source == "topic" and m.task.topic == "/instruction"
    state = m.feature("observation.state")
    assert state is not None and len(state.joints) == 9 and state.interpolation == "linear"
    assert m.staleness_ns(state) == 50_000_000
    assert m.feature("observation.images.front").is_image
    assert m.topics == sorted(set(m.topics))
    assert "/instruction" in m.topics


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("data", FieldSelector("data")),
        ("data[0:7]", FieldSelector("data", 0, 7)),
        ("data[3]", FieldSelector("data", 3, None, True)),
        ("position[:2]", FieldSelector("position", None, 2)),
        ("position[-2:]", FieldSelector("position", -2, None)),
    ],
)
def test_field_selector_parse(text: str, want: FieldSelector) -> None:
    sel = FieldSelector.parse(text)
    assert sel == want
    assert FieldSelector.parse(str(sel)) == sel


def test_field_selector_apply() -> None:
    values = list(range(10))
    assert FieldSelector.parse("data[0:7]").apply(values) == values[0:7]
    assert FieldSelector.parse("data[3]").apply(values) == [3]
    assert FieldSelector.parse("data[-1]").apply(values) == [9]
    assert FieldSelector.parse("data").apply(values) == values


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ('[features."observation.images.cam"]\ntopic = "/c"\nwidth = 64\n', "set both > 0"),
        ('[features."../escape"]\ntopic = "/x"\n', r"must match \[A-Za-z0-9_.-\]\+"),
        ('[features."observation.state2"]\ntopic = "/x"\ninterpolation = "cubic"\n', "interpolation = 'cubic'"),
        ('[features."observation.state2"]\ntopic = "/x"\nfield = "data[a:b]"\n', "field selector"),
        ('[features."observation.state2"]\ntopic = "/x"\nbogus = 1\n', "unknown key bogus"),
        ('[features."observation.state2"]\ntopic = "/x"\nmax_staleness_s = -1\n', "must be > 0"),
        ('[features."observation.state2"]\ntopic = "/x"\nscale = "big"\n', "should be int or float"),
        ('[features."observation.state2"]\nfield = "data"\n', "needs topic"),
        ('[features.action]\nderive = "next_state"\ntopic = "/x"\n', "both topic"),
        ('[features."observation.images.a.b"]\ntopic = "/c"\n', "one word"),
    ],
)
def test_bad_feature_tables(tmp_path: Path, extra: str, match: str) -> None:
    with pytest.raises(MappingError, match=match):
        load_mapping(write(tmp_path, BASE + extra))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[dataset]\nfps = 10\n[task]\ntext = "x"\n', "maps no numeric stream"),
        ('[task]\nsource="fixed"\ntext="x"\n[features."observation.state"]\ntopic="/j"\n', "fps is required"),
        (BASE.replace("fps = 10", "fps = 0"), "fps = 0 must be in"),
        (BASE.replace("fps = 10", "fps = 10.5"), "should be int"),
        (BASE.replace("fps = 10", "fps = true"), "should be int"),
        (BASE + "[extra]\n", "unknown key extra in \\[top level\\]"),
        (BASE.replace('source = "fixed"', 'source = "topic"'), "needs topic"),
        (BASE.replace('source = "fixed"', 'source = "magic"'), "source = 'magic'"),
        (BASE + '[robot]\nname = "panda"\nurdf = "x.urdf"\n', "pick one"),
        (BASE + '[sync]\nstamp = "gps"\n', "stamp = 'gps'"),
        ("not = [valid", "not valid TOML"),
    ],
)
def test_bad_mapping_files(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(MappingError, match=match) as info:
        load_mapping(write(tmp_path, text))
    assert str(tmp_path / "m.toml") in str(info.value)
    assert "\n" not in str(info.value).strip()


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MappingError, match="cannot read mapping"):
        load_mapping(tmp_path / "absent.toml")
