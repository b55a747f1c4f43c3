"""The installed Python class of a ROS 2 message type name, for the recorder's and the replay's raw endpoints."""

from __future__ import annotations

import importlib

from hydraulic_ftc.bag.errors import MessageTypeError


def message_class(msgtype: str) -> type:
    """The installed Python class of ``msgtype`` (``"sensor_msgs/msg/JointState"``).

    ``rosidl_runtime_py.utilities.get_message`` when installed, else an import of ``pkg.msg``.

    Raises
    ------
    MessageTypeError
        The name is not ``pkg/msg/Name``, or the type is not installed.
    """
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    if get_message is not None:
        try:
            return get_message(msgtype)
        except (AttributeError, ModuleNotFoundError, ValueError) as exc:
            raise MessageTypeError(f"message type {msgtype} is not installed: {exc}") from exc
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise MessageTypeError(f"message type {msgtype!r} is not of the form pkg/msg/Name")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError) as exc:
        raise MessageTypeError(f"message type {msgtype} is not installed: {exc}") from exc
