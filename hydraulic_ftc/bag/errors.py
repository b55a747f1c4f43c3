"""Errors of the bag writer and the run bag reader."""

from __future__ import annotations

from hydraulic_ftc.errors import HydraulicFtcError


class BagError(HydraulicFtcError):
    """A bag cannot be written, or read back, as asked."""


class BagExistsError(BagError, FileExistsError):
    """The bag path exists already; bags are never overwritten or appended to."""

    def __init__(self, path: object) -> None:
        self.path = path
        super().__init__(f"bag path '{path}' exists already; remove it or choose another path")


class RecorderError(BagError):
    """The live recorder is misconfigured (bad topic name or regex) or used out of order.

    Also raised by ``BagRecorder.close`` when writing failed while recording (disk
    full, I/O error); the original ``OSError`` is the ``__cause__``.
    """


class MessageTypeError(BagError):
    """A message type name that is malformed or whose Python class is not installed."""


class RunBagError(BagError):
    """A bag cannot be read back as a run: its content does not fit the topic table or the configuration."""


class NotABagError(RunBagError, FileNotFoundError):
    """The path is not a rosbag2 bag directory (no ``metadata.yaml`` in it)."""

    def __init__(self, path: object, why: str) -> None:
        self.path = path
        super().__init__(f"'{path}' is not a rosbag2 bag directory: {why}")


class CorruptBagError(RunBagError):
    """A bag's files cannot be parsed: truncated, corrupt, or not what ``metadata.yaml`` says."""


class MissingTopicError(RunBagError):
    """A topic the run needs is not in the bag (no connection for it)."""

    def __init__(self, path: object, topic: str, present: list[str]) -> None:
        self.path = path
        self.topic = topic
        super().__init__(f"bag '{path}' has no topic {topic}; it has {', '.join(present) or 'no topics'}")


class ChannelError(RunBagError):
    """A topic's ``name`` list lacks labels the configuration asks for (wrong joint names), or repeats one."""

    def __init__(self, topic: str, missing: list[str], names: list[str], repeated: list[str] | None = None) -> None:
        self.topic = topic
        self.missing = missing
        self.repeated = repeated or []
        self.names = names
        problems = [f"lack {missing}"] if missing else []
        problems += [f"repeat {self.repeated}"] if self.repeated else []
        super().__init__(
            f"{topic}: names {names} {' and '.join(problems)} (joint names or channel labels do not match the "
            "configuration)"
        )


class RecoverError(BagError):
    """A bag directory cannot be recovered (``hydraulic-ftc bag recover``): the message says why."""


class NoMcapFileError(RecoverError, FileNotFoundError):
    """The path is not a directory, or holds no MCAP file (or several, where one is expected)."""

    def __init__(self, path: object, why: str) -> None:
        self.path = path
        super().__init__(f"'{path}' cannot be recovered: {why}")


class NotMcapError(RecoverError):
    """The bag's file does not start as an MCAP file of profile ros2 (magic and header record)."""

    def __init__(self, path: object, why: str) -> None:
        self.path = path
        super().__init__(f"'{path}' is not an MCAP file: {why}")


class UnrecoverableError(RecoverError):
    """The MCAP file starts well but no record after its header is intact: there is nothing to recover."""
