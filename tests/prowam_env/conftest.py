"""Fixtures for the environment tests: the generator script and its episode 0 (seed 0)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data"


@pytest.fixture(scope="session")
def gen() -> ModuleType:
    """``sample_data/generate.py`` as a module."""
    spec = importlib.util.spec_from_file_location("prowam_env_tests_generate", SAMPLE / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need the module to be registered
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def gen_episode0(gen: ModuleType) -> tuple[Any, Any, Any]:
    """(model, data, episode): the generator's episode 0 under seed 0, simulated (joints per tick)."""
    model, data = gen.load_panda()
    ep = gen.plan_episode(model, data, 0, 0)
    gen.simulate(model, data, ep)
    return model, data, ep
