"""Config tables: optional nested configs and lists read from TOML, and the error naming file and key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from prowam_data.tomlconfig import dataclass_from, from_table, read_toml, to_table


class ConfigError(ValueError):
    pass


@dataclass
class Inner:
    matrix: list[list[float]] = field(default_factory=list)
    name: str = "x"


@dataclass
class Outer:
    steps: int = 1
    inner: Inner | None = None


def test_an_optional_nested_config_and_a_list_of_lists(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[model]\nsteps = 3\n[model.inner]\nmatrix = [[1, 2.5], [3, 4]]\nname = "cam"\n')
    cfg = dataclass_from(Outer, read_toml(path, ConfigError, {"model"})["model"], "model", path, ConfigError)
    assert cfg == Outer(steps=3, inner=Inner(matrix=[[1.0, 2.5], [3.0, 4.0]], name="cam"))
    assert all(isinstance(v, float) for row in cfg.inner.matrix for v in row)
    assert from_table(Outer, to_table(cfg)) == cfg  # JSON round trip
    assert from_table(Outer, {"inner": None}) == Outer()  # JSON null: no nested config


def test_a_wrong_element_type_names_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[model.inner]\nmatrix = [["a"]]\n')
    with pytest.raises(ConfigError, match=r"c\.toml: \[model\.inner\] matrix = \[\['a'\]\] should be a list of a list"):
        dataclass_from(Outer, read_toml(path, ConfigError, {"model"})["model"], "model", path, ConfigError)
