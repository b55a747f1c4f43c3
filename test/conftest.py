"""Shared fixtures: the default configuration and params files derived from it."""

from __future__ import annotations

import copy
import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

# Graphs in these tests talk over loopback only, each on its own ROS_DOMAIN_ID, so parallel runs never meet.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

REPO_ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("hydraulic_ftc") is None:  # not installed: use the source tree
    sys.path.insert(0, str(REPO_ROOT))

from hydraulic_ftc.config import Config, load_config  # noqa: E402

DEFAULT_YAML = REPO_ROOT / "config" / "default.yaml"
MINIMAL_YAML = "/**:\n  ros__parameters:\n    rate_hz: 1000.0\n"


@pytest.fixture(scope="session")
def default_config_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``config/default.yaml`` when the repository has one, else a minimal file (all defaults)."""
    if DEFAULT_YAML.is_file():
        return DEFAULT_YAML
    path = tmp_path_factory.mktemp("default_config") / "default.yaml"
    path.write_text(MINIMAL_YAML)
    return path


@pytest.fixture(scope="session")
def default_config(default_config_path: Path) -> Config:
    return load_config(default_config_path)


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def write_overridden(default_path: Path, target: Path, overrides: dict[str, dict[str, Any]]) -> Path:
    """Write ``target``: the default params file with ``{node: {param tree}}`` merged into its sections."""
    doc = yaml.safe_load(default_path.read_text()) or {}
    for node, params in overrides.items():
        section = doc.setdefault(node, {"ros__parameters": {}})
        section["ros__parameters"] = _deep_merge(section.get("ros__parameters") or {}, params)
    target.write_text(yaml.safe_dump(doc, sort_keys=False))
    return target


@pytest.fixture(scope="session")
def derived_config_path(default_config_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """Session-wide factory like ``overridden_config_path``, for module-scoped fixtures."""

    def make(overrides: dict[str, dict[str, Any]]) -> Path:
        return write_overridden(default_config_path, tmp_path_factory.mktemp("derived") / "params.yaml", overrides)

    return make


@pytest.fixture
def overridden_config_path(default_config_path: Path, tmp_path: Path) -> Callable[..., Path]:
    """Factory: ``overridden_config_path({"ftc_controller": {"alpha": 1.0}})`` -> a params file path."""
    counter = iter(range(1_000_000))

    def make(overrides: dict[str, dict[str, Any]]) -> Path:
        return write_overridden(default_config_path, tmp_path / f"params_{next(counter)}.yaml", overrides)

    return make


@pytest.fixture
def params_file(tmp_path: Path) -> Callable[[str], Path]:
    """Factory: write literal YAML text to a file in tmp_path and return its path."""
    counter = iter(range(1_000_000))

    def make(text: str) -> Path:
        path = tmp_path / f"literal_{next(counter)}.yaml"
        path.write_text(text)
        return path

    return make
