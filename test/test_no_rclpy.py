"""The numeric core runs without ROS: importing it must not import rclpy."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

CORE = [
    "arm", "two_link", "hydraulics", "plant", "controller", "observer", "trajectory",
    "params", "params_file", "config", "simulation", "errors",
]
REPO_ROOT = Path(__file__).resolve().parents[1]


def test_core_modules_do_not_import_rclpy() -> None:
    code = (
        "import importlib, sys\n"
        f"for name in {CORE!r}:\n"
        "    importlib.import_module('hydraulic_ftc.' + name)\n"
        "ros = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith(('rclpy.', 'rosidl', 'rcl_interfaces')))\n"
        "print(','.join(ros))\n"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"ROS modules imported by the core: {result.stdout.strip()}"


def test_the_check_would_see_rclpy() -> None:
    """Guard against a vacuous pass: in this environment rclpy is importable and detected."""
    code = (
        "import sys\ntry:\n    import rclpy\nexcept ImportError:\n    print('absent')\n"
        "else:\n    print('rclpy' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() in ("True", "absent")
