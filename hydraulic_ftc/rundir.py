"""The run directory that ``simulate`` and ``launch`` both write: bag, figures, summary."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from hydraulic_ftc.config import Config
from hydraulic_ftc.errors import HydraulicFtcError
from hydraulic_ftc.simulation import Trace


def fresh_dir(path: Path) -> Path:
    """Create ``path``; refuse one that exists and is not empty."""
    if path.exists() and any(path.iterdir()):
        raise HydraulicFtcError(f"output directory {path} exists and is not empty; choose another with --output")
    path.mkdir(parents=True, exist_ok=True)
    return path


def copy_params(config_path: Path, out: Path) -> None:
    shutil.copyfile(config_path, out / "params.yaml")


def write_products(out: Path, trace: Trace, cfg: Config, extra: dict[str, Any]) -> dict[str, Any]:
    """figures/ and summary.json from ``trace``; ``extra`` entries are added to the summary."""
    from hydraulic_ftc.figures import write_figures
    from hydraulic_ftc.metrics import summarize

    write_figures(trace, cfg, out / "figures")
    summary = summarize(trace, cfg)
    summary.update(extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
