"""Errors of the bag writer."""

from __future__ import annotations

from hydraulic_ftc.errors import HydraulicFtcError


class BagError(HydraulicFtcError):
    """A bag cannot be written as asked."""


class BagExistsError(BagError, FileExistsError):
    """The bag path exists already; bags are never overwritten or appended to."""

    def __init__(self, path: object) -> None:
        self.path = path
        super().__init__(f"bag path '{path}' exists already; remove it or choose another path")
