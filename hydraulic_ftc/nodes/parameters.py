"""Declaring the package's parameter specs on a node and reading them back, validated."""

from __future__ import annotations

import math
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from hydraulic_ftc.errors import ParameterError
from hydraulic_ftc.params import (
    BOOL,
    COMMON,
    DOUBLE,
    DOUBLE_ARRAY,
    INTEGER,
    STRING,
    STRING_ARRAY,
    ParamSpec,
    resolve,
)

_TYPES = {
    DOUBLE: (ParameterType.PARAMETER_DOUBLE, Parameter.Type.DOUBLE),
    INTEGER: (ParameterType.PARAMETER_INTEGER, Parameter.Type.INTEGER),
    STRING: (ParameterType.PARAMETER_STRING, Parameter.Type.STRING),
    DOUBLE_ARRAY: (ParameterType.PARAMETER_DOUBLE_ARRAY, Parameter.Type.DOUBLE_ARRAY),
    STRING_ARRAY: (ParameterType.PARAMETER_STRING_ARRAY, Parameter.Type.STRING_ARRAY),
    BOOL: (ParameterType.PARAMETER_BOOL, Parameter.Type.BOOL),
}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """A ROS descriptor: type, description, read-only flag and (closed) range of ``spec``."""
    ros_type, _ = _TYPES[spec.kind]
    desc = ParameterDescriptor(
        name=spec.name,
        type=ros_type,
        description=spec.description + (f" ({spec.allowed()})" if spec.choices or math.isfinite(spec.lo) else ""),
        read_only=spec.read_only,
    )
    if spec.kind in (DOUBLE, INTEGER) and math.isfinite(spec.lo) and math.isfinite(spec.hi):
        if spec.kind == DOUBLE:
            desc.floating_point_range = [FloatingPointRange(from_value=spec.lo, to_value=spec.hi, step=0.0)]
        else:
            desc.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    return desc


def declare(node: Node, specs: tuple[ParamSpec, ...]) -> dict[str, Any]:
    """Declare shared and own ``specs`` on ``node``; return the validated values.

    Raises ParameterError naming the parameter for a wrong type (rclpy's strict
    typing) or a value outside what the spec allows.
    """
    values: dict[str, Any] = {}
    common = {s.name for s in COMMON}
    # rclpy silently drops an override that violates a descriptor's range and keeps the default;
    # check the given values first, so a bad value stops the node instead of being ignored.
    overrides = getattr(node, "_parameter_overrides", {})
    for spec in (*COMMON, *specs):
        if spec.name in overrides and overrides[spec.name].type_ != Parameter.Type.NOT_SET:
            given = overrides[spec.name].value
            try:
                spec.check(list(given) if isinstance(given, (list, tuple)) or hasattr(given, "tolist") else given)
            except ParameterError as exc:
                name = spec.name if spec.name in common else f"{node.get_name()}.{spec.name}"
                raise ParameterError(name, exc.value, exc.allowed) from None
    for spec in (*COMMON, *specs):
        _, ptype = _TYPES[spec.kind]
        try:
            if spec.default == [] or spec.default is None:
                node.declare_parameter(spec.name, ptype, descriptor(spec))
            else:
                node.declare_parameter(spec.name, spec.default, descriptor(spec))
            value = node.get_parameter(spec.name).value
        except ParameterUninitializedException:
            value = []  # an empty list in a params file leaves an array parameter unset
        except InvalidParameterTypeException as exc:
            raise ParameterError(
                spec.name, str(exc).split("'")[3] if "'" in str(exc) else "?", f"must be a {spec.kind}"
            ) from None
        if spec.kind in (DOUBLE_ARRAY, STRING_ARRAY):
            value = list(value)
        values[spec.name] = value
    common = resolve(COMMON, {s.name: values[s.name] for s in COMMON}, "/**")
    own = resolve(specs, {s.name: values[s.name] for s in specs}, node.get_name())
    return {**common, **own}
