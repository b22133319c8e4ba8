"""Mappings with several sources per feature, HDF5 datasets, [hdf5] and [episodes]: valid and malformed."""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_data.mapping import MappingError, load_mapping

BASE = """
[dataset]
fps = 10
[task]
source = "fixed"
text = "do it"
"""
TWO_ARMS = """
[features."observation.state"]
sources = [
  { topic = "/left/joint_states", joints = ["l1", "l2"] },
  { topic = "/right/joint_states", joints = ["r1"], max_staleness_s = 0.5, interpolation = "hold" },
]
interpolation = "linear"
max_staleness_s = 0.2
scale = 2.0
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


def test_sources_inherit_the_feature_defaults(tmp_path: Path) -> None:
    m = load_mapping(write(tmp_path, BASE + TWO_ARMS))
    state = m.feature("observation.state")
    assert state is not None and len(state.parts) == 2
    left, right = state.parts
    assert (left.topic, left.joints, left.interpolation, left.scale) == (
        "/left/joint_states",
        ("l1", "l2"),
        "linear",
        2,
    )
    assert (right.interpolation, m.staleness_ns(right), m.staleness_ns(left)) == ("hold", 500_000_000, 200_000_000)
    assert m.topics == ["/left/joint_states", "/right/joint_states"]
    one = load_mapping(write(tmp_path, BASE + '[features."observation.state"]\ntopic = "/j"\n'))
    assert one.features[0].parts == (one.features[0],)  # the one-topic form is its own source


def test_hdf5_episodes_and_attribute_task(tmp_path: Path) -> None:
    text = BASE.replace('source = "fixed"\ntext = "do it"', 'source = "attribute"\nkey = "problem_info.x"')
    text += '[hdf5]\nrate_hz = 15\nmask = "train"\n[features."observation.state"]\ndataset = "obs/joint_states"\n'
    text += '[features."observation.images.agentview"]\ndataset = "obs/agentview_rgb"\nflip = "both"\n'
    m = load_mapping(write(tmp_path, text))
    assert (m.hdf5.rate_hz, m.hdf5.mask, m.task.source) == (15.0, "train", "attribute")
    assert m.topics == ["obs/agentview_rgb", "obs/joint_states"]
    split = load_mapping(write(tmp_path, BASE + '[episodes]\nsplit = "gap"\nmin_gap_s = 2\n' + TWO_ARMS))
    assert (split.episodes.split, split.episodes.min_gap_s) == ("gap", 2.0)


SOURCE = '[features."observation.state"]\n'


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (SOURCE + "sources = []\n", "should be a non-empty list of tables"),
        (SOURCE + 'sources = ["/j"]\n', "should be a non-empty list of tables"),
        (SOURCE + 'topic = "/j"\nsources = [{ topic = "/k" }]\n', "has sources and topic; put them in each source"),
        (SOURCE + 'sources = [{ topic = "/k", derive = "next_state" }]\n', r"sources\[0\]\] derive belongs to the"),
        (SOURCE + 'sources = [{ field = "data" }]\n', r"sources\[0\]\] needs topic"),
        (SOURCE + 'sources = [{ topic = "/k", bogus = 1 }]\n', r"unknown key bogus in \[features.*sources\[0\]\]"),
        (SOURCE + 'sources = [{ topic = "/k", interpolation = "cubic" }]\n', "interpolation = 'cubic'"),
        (SOURCE + 'sources = [{ topic = "/k", dataset = "/d" }]\n', "has both topic = '/k' and dataset = '/d'"),
        (SOURCE + 'topic = "/k"\nflip = "vertical"\n', "flip is only for observation.images"),
        ('[features."observation.images.c"]\nsources = [{ topic = "/k" }]\n', "images take one topic, not sources"),
        ('[features."observation.images.c"]\ntopic = "/k"\nflip = "diagonal"\n', "flip = 'diagonal'"),
        (SOURCE + 'topic = "/k"\n[features.action]\ndataset = "/action"\n', "mixes topic = and dataset ="),
        ('[features.action]\nderive = "next_state"\nsources = [{ topic = "/k" }]\n', "has both sources and derive"),
        (SOURCE + 'topic = "/k"\n[hdf5]\nrate_hz = -1\n', "rate_hz = -1.0 must be > 0"),
        (SOURCE + 'topic = "/k"\n[hdf5]\nrate = 5\n', r"unknown key rate in \[hdf5\]"),
        (SOURCE + 'topic = "/k"\n[episodes]\nsplit = "time"\n', "split = 'time'; expected one of"),
        (SOURCE + 'topic = "/k"\n[episodes]\nsplit = "topic"\n', 'split = "topic" needs topic'),
        (SOURCE + 'topic = "/k"\n[episodes]\nsplit = "topic"\ntopic = "/m"\nstop = "start"\n', "start and stop"),
        (SOURCE + 'topic = "/k"\n[episodes]\nsplit = "gap"\nmin_gap_s = 0\n', "min_gap_s = 0.0 must be > 0"),
        ('[features."observation.x"]\ntopic = "/k"\n[episodes]\nsplit = "gap"\n', 'split = "gap" needs topic'),
    ],
)
def test_bad_source_tables(tmp_path: Path, extra: str, match: str) -> None:
    with pytest.raises(MappingError, match=match) as info:
        load_mapping(write(tmp_path, BASE + extra))
    assert str(tmp_path / "m.toml") in str(info.value) and "\n" not in str(info.value)


def test_attribute_task_needs_a_key(tmp_path: Path) -> None:
    text = BASE.replace('source = "fixed"', 'source = "attribute"') + SOURCE + 'dataset = "/q"\n'
    with pytest.raises(MappingError, match='source = "attribute" needs key'):
        load_mapping(write(tmp_path, text))
