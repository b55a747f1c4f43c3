"""JointState CDR cases shared by the serializer test (test_run_bag) and the decoder test (test_run_reader)."""

from __future__ import annotations

import numpy as np

# (names, (len(position), len(velocity), len(effort))): every string padding length, multi-byte UTF-8 and an
# empty name, empty arrays, and the channel layouts of the graph.
LAYOUTS = [
    (["joint1", "joint2"], (2, 0, 0)),
    (["joint1", "joint2"], (2, 2, 2)),
    (["joint1", "joint2"], (2, 2, 0)),
    (["a", "bc", "def", "ghij", "klmno"], (5, 0, 3)),
    (["gelenk/ü", "関節/P1", ""], (0, 3, 1)),
    ([], (0, 0, 0)),
    ([f"j{i}/xs" for i in range(7)], (7, 7, 7)),
]

EDGE_STAMPS = np.array([0, 1, 999_999_999, 10**9, 10**9 + 1, 123_456_789_012, (2**31 - 1) * 10**9 + 999_999_999])
"""Stamps [ns] at the seconds/nanoseconds boundaries and the int32 limit."""

EDGE_VALUES = np.array(
    [
        0.0,
        -0.0,
        1.0,
        -1.5,
        np.pi,
        5e-324,
        2.2250738585072014e-308,
        1.7976931348623157e308,
        -1.7976931348623157e308,
        np.inf,
        -np.inf,
        np.nan,
        1e-300,
        -7.25e12,
    ]
)
"""float64 values that a byte-level codec gets wrong first: signed zero, subnormals, extremes, inf, NaN."""
