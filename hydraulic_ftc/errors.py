"""The one error hierarchy of hydraulic_ftc."""

from __future__ import annotations


class HydraulicFtcError(Exception):
    """Base of every error raised on purpose by hydraulic_ftc."""


class ParameterError(HydraulicFtcError, ValueError):
    """A parameter has a value that is not allowed.

    The message names the parameter, the value and what is allowed.
    """

    def __init__(self, name: str, value: object, allowed: str) -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"parameter '{name}' = {value!r}: {allowed}")


class ConfigError(HydraulicFtcError, ValueError):
    """A parameter file cannot be read or is not in ROS 2 params-file format."""


class InfeasibleError(HydraulicFtcError):
    """A reference asks for pressures, stroke or postures the arm cannot provide."""
