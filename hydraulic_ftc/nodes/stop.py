"""The stop request of a node process: set by SIGINT or SIGTERM, polled by its spin loop."""

from __future__ import annotations

import signal


class StopRequest:
    """A flag a signal handler sets and the main loop reads.

    Not ``threading.Event``: its ``set`` takes a lock, so a second signal that
    arrives while the handler of the first is inside ``set`` deadlocks the main
    thread on that lock (seen: a node hung for good after SIGINTs at its
    launcher's death). Python runs signal handlers in the main thread between
    bytecodes, so a plain attribute needs no lock. A flag, not an exception: an
    exception raised inside an executor callback would be swallowed by the
    executor instead of ending the spin.
    """

    def __init__(self) -> None:
        self._requested = False

    def set(self) -> None:
        self._requested = True

    def is_set(self) -> bool:
        return self._requested

    def install(self) -> None:
        """Make SIGINT and SIGTERM request the stop."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: object) -> None:
        self._requested = True
