"""Reading ROS 2 parameter files (``node_name: ros__parameters: ...``).

The same file feeds the offline simulator and, through ``--params-file``, the
nodes. Nested mappings become dotted names (``arm.l1``) as rclpy makes them,
and ``/**`` applies to every node, overridden by the node's own section.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from hydraulic_ftc.errors import ConfigError

WILDCARD = "/**"


def _flatten(prefix: str, tree: dict[str, Any], out: dict[str, Any]) -> None:
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            _flatten(f"{name}.", value, out)
        else:
            out[name] = value


def read_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Node name -> flat ``{dotted.name: value}`` for every section of the file."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such parameter file") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping of node names to 'ros__parameters'")
    sections: dict[str, dict[str, Any]] = {}
    for node, body in doc.items():
        if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
            raise ConfigError(f"{path}: section '{node}' must hold exactly one key, 'ros__parameters'")
        params = body["ros__parameters"] or {}
        if not isinstance(params, dict):
            raise ConfigError(f"{path}: '{node}.ros__parameters' must be a mapping")
        flat: dict[str, Any] = {}
        _flatten("", params, flat)
        sections[str(node).lstrip("/") if node != WILDCARD else WILDCARD] = flat
    return sections


def node_values(sections: dict[str, dict[str, Any]], node: str) -> dict[str, Any]:
    """The values one node sees: ``/**`` first, its own section on top."""
    values = dict(sections.get(WILDCARD, {}))
    values.update(sections.get(node, {}))
    return values
