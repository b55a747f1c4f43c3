"""Parameter files: every bad value is refused with an error naming the parameter."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from numpy.testing import assert_allclose

from hydraulic_ftc.config import load_config
from hydraulic_ftc.errors import ConfigError, ParameterError
from hydraulic_ftc.params_file import WILDCARD, node_values, read_params_file

# (overrides merged into the default params file, regex the message must match)
BAD_VALUES: list[tuple[str, dict[str, Any], str]] = [
    ("negative mass", {"/**": {"arm": {"m1": -1.0}}}, r"'arm\.m1' = -1\.0: must be in \(0"),
    ("zero length", {"/**": {"arm": {"l2": 0.0}}}, r"'arm\.l2'"),
    ("negative gravity", {"/**": {"arm": {"g": -9.8}}}, r"'arm\.g'"),
    ("non-Hurwitz gains", {"ftc_controller": {"gains": [4.0, 1.0, 1.0]}}, r"'ftc_controller\.gains'.*Hurwitz"),
    ("negative gain", {"ftc_controller": {"gains": [-4.0, 9.0, 4.5]}}, r"'ftc_controller\.gains'"),
    ("two gains", {"ftc_controller": {"gains": [4.0, 9.0]}}, r"'ftc_controller\.gains'.*\[k1, k2, k3\]"),
    ("integer gains", {"ftc_controller": {"gains": [4, 9, 4.5]}}, r"'ftc_controller\.gains'.*double"),
    ("alpha 0", {"ftc_controller": {"alpha": 0.0}}, r"'ftc_controller\.alpha' = 0\.0: must be in \(0, 1\]"),
    ("alpha 1.5", {"ftc_controller": {"alpha": 1.5}}, r"'ftc_controller\.alpha' = 1\.5"),
    ("sigma 1/2", {"ftc_observer": {"sigma": 0.5}}, r"'ftc_observer\.sigma' = 0\.5: must be in \(0\.5, 1\]"),
    ("sigma 1.2", {"ftc_observer": {"sigma": 1.2}}, r"'ftc_observer\.sigma' = 1\.2"),
    ("one observer gain", {"ftc_observer": {"gains": [2.0]}}, r"'ftc_observer\.gains'"),
    ("V1 < 0 far from neutral", {"plant_simulator": {"initial_positions": [0.0, 2.7]}},
     r"initial_positions.*outside its stroke"),
    ("V2 < 0 far from neutral", {"plant_simulator": {"initial_positions": [1.3, 1.5]}},
     r"initial_positions.*outside its stroke"),
    ("V10 tiny", {"/**": {"hydraulics": {"V10": 1.0e-6, "neutral_positions": [1.3, 2.7]}},
                  "plant_simulator": {"initial_positions": [1.25, 2.7]}},
     r"initial_positions.*outside its stroke"),
    ("V20 tiny", {"/**": {"hydraulics": {"V20": 1.0e-9, "neutral_positions": [1.3, 2.7]}},
                  "plant_simulator": {"initial_positions": [1.3, 2.65]}},
     r"initial_positions.*outside its stroke"),
    ("rate 0", {"/**": {"rate_hz": 0.0}}, r"'rate_hz' = 0\.0: must be in \(0"),
    ("rate < 0", {"/**": {"rate_hz": -1000.0}}, r"'rate_hz' = -1000\.0"),
    ("rate not a whole ns", {"/**": {"rate_hz": 3000.0}}, r"'rate_hz'.*nanoseconds"),
    ("three initial positions", {"plant_simulator": {"initial_positions": [1.3, 2.7, 0.1]}},
     r"'plant_simulator\.initial_positions'.*2 elements"),
    ("three neutral positions", {"/**": {"hydraulics": {"neutral_positions": [1.3, 2.7, 0.0]}}},
     r"'hydraulics\.neutral_positions'.*2 elements"),
    ("three initial pressures", {"plant_simulator": {"initial_pressures": [1.0e6, 2.0e6, 3.0e6]}},
     r"'plant_simulator\.initial_pressures'.*4 elements"),
    ("initial pressure above Ps", {"plant_simulator": {"initial_pressures": [2.0e7, 5.0e6, 5.0e6, 5.0e6]}},
     r"'plant_simulator\.initial_pressures'.*outside"),
    ("pressure sum too small to hold", {"plant_simulator": {"initial_pressure_sum": 1.0e5}},
     r"'plant_simulator\.initial_pressure_sum'.*outside"),
    ("integer rate", {"/**": {"rate_hz": 1000}}, r"'rate_hz' = 1000: must be a double \(write 1000\.0\)"),
    ("string mass", {"/**": {"arm": {"m2": "heavy"}}}, r"'arm\.m2'.*double"),
    ("bool where double", {"/**": {"valve": {"tau_s": True}}}, r"'valve\.tau_s'.*double"),
    ("NaN", {"/**": {"hydraulics": {"beta_e": math.nan}}}, r"'hydraulics\.beta_e'.*finite"),
    ("zero spool limit", {"/**": {"valve": {"xs_max": 0.0}}}, r"'valve\.xs_max'"),
    ("Pr above Ps", {"/**": {"hydraulics": {"Pr": 2.0e7}}}, r"'hydraulics\.Ps'.*must exceed"),
    ("duplicate joint names", {"/**": {"joint_names": ["a", "a"]}}, r"'joint_names'.*distinct"),
    ("unknown arm model", {"/**": {"arm": {"model": "scara"}}}, r"'arm\.model'.*two_link"),
    ("zero substeps", {"plant_simulator": {"substeps": 0}}, r"'plant_simulator\.substeps'"),
    ("float substeps", {"ftc_observer": {"substeps": 2.0}}, r"'ftc_observer\.substeps'.*integer"),
    ("unknown trajectory", {"trajectory_generator": {"kind": "circle"}}, r"'trajectory_generator\.kind'"),
    ("one waypoint", {"trajectory_generator": {"kind": "waypoints", "waypoints": [1.3, 2.7], "durations": []}},
     r"'trajectory_generator\.waypoints'"),
    ("durations count", {"trajectory_generator": {"kind": "waypoints", "waypoints": [1.3, 2.7, 1.2, 2.8],
                                                  "durations": [1.0, 1.0]}}, r"'trajectory_generator\.durations'"),
    ("three centers", {"trajectory_generator": {"center": [1.25, 2.75, 0.0]}}, r"'trajectory_generator\.center'"),
    ("unknown node parameter", {"ftc_controller": {"gainz": [4.0, 9.0, 4.5]}},
     r"'ftc_controller\.gainz'.*is not a parameter"),
    ("unknown shared parameter", {"/**": {"bogus": 1.0}}, r"bogus.*is not a parameter"),
    ("unknown nested parameter", {"/**": {"arm": {"m3": 1.0}}}, r"arm\.m3.*is not a parameter"),
    ("plant parameter under /**", {"/**": {"substeps": 2}}, r"substeps.*is not a parameter"),
]


@pytest.mark.parametrize("overrides, pattern", [c[1:] for c in BAD_VALUES], ids=[c[0] for c in BAD_VALUES])
def test_bad_parameter_is_refused_by_name(
    overridden_config_path: Callable[..., Path], overrides: dict[str, Any], pattern: str
) -> None:
    path = overridden_config_path(overrides)
    with pytest.raises(ParameterError, match=pattern):
        load_config(path)


def test_shared_parameter_with_a_bad_value_in_a_node_section_is_refused(
    overridden_config_path: Callable[..., Path],
) -> None:
    """``arm.m1`` is a shared (/**) parameter, accepted in a node's section as the node would see
    it; a negative mass there must be refused like anywhere else, not silently ignored."""
    path = overridden_config_path({"plant_simulator": {"arm": {"m1": -1.0}}})
    with pytest.raises(ParameterError, match=r"arm\.m1"):
        load_config(path)


def test_integer_where_double_expected_in_a_literal_file(params_file: Callable[[str], Path]) -> None:
    with pytest.raises(ParameterError, match=r"'rate_hz' = 1000: must be a double \(write 1000\.0\)"):
        load_config(params_file("/**:\n  ros__parameters:\n    rate_hz: 1000\n"))


def test_parameter_error_carries_name_value_and_rule(overridden_config_path: Callable[..., Path]) -> None:
    with pytest.raises(ParameterError) as info:
        load_config(overridden_config_path({"ftc_controller": {"alpha": 1.5}}))
    assert info.value.name == "ftc_controller.alpha"
    assert info.value.value == 1.5
    assert "(0, 1]" in info.value.allowed
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("- 1\n- 2\n", r"expected a mapping of node names"),
        ("just a string\n", r"expected a mapping of node names"),
        ("", r"expected a mapping of node names"),
        ("plant_simulator:\n  initial_positions: [1.3, 2.7]\n",
         r"'plant_simulator' must hold exactly one key, 'ros__parameters'"),
        ("/**:\n  ros__parameters:\n    rate_hz: 1000.0\n  extra: 1\n", r"exactly one key"),
        ("/**:\n  ros__parameters: [1.0, 2.0]\n", r"'/\*\*\.ros__parameters' must be a mapping"),
        ("/**:\n  ros__parameters: {rate_hz: [1000.0\n", r"not valid YAML"),
    ],
    ids=["list", "scalar", "empty", "no ros__parameters", "extra key", "list parameters", "broken yaml"],
)
def test_non_params_file_yaml_is_refused(params_file: Callable[[str], Path], text: str, pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        load_config(params_file(text))


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no such parameter file"):
        load_config(tmp_path / "nope.yaml")


# ------------------------------------------------------------------- wildcard semantics

def test_node_values_wildcard_then_node_section_on_top() -> None:
    sections = {WILDCARD: {"a": 1.0, "b": 2.0}, "n1": {"b": 3.0, "c": 4.0}, "n2": {}}
    assert node_values(sections, "n1") == {"a": 1.0, "b": 3.0, "c": 4.0}
    assert node_values(sections, "n2") == {"a": 1.0, "b": 2.0}
    assert node_values(sections, "other") == {"a": 1.0, "b": 2.0}
    assert node_values({"n1": {"x": 1.0}}, "n1") == {"x": 1.0}
    assert node_values({}, "n1") == {}
    assert sections[WILDCARD] == {"a": 1.0, "b": 2.0}  # not modified by the merge


def test_read_params_file_flattens_and_normalises_node_names(params_file: Callable[[str], Path]) -> None:
    path = params_file(
        "/**:\n  ros__parameters:\n    arm:\n      m1: 310.0\n      l1: 3.0\n    rate_hz: 500.0\n"
        "/plant_simulator:\n  ros__parameters:\n    substeps: 3\n    arm.m2: 230.0\n"
        "ftc_controller:\n  ros__parameters:\n"
    )
    sections = read_params_file(path)
    assert sections == {
        WILDCARD: {"arm.m1": 310.0, "arm.l1": 3.0, "rate_hz": 500.0},
        "plant_simulator": {"substeps": 3, "arm.m2": 230.0},
        "ftc_controller": {},
    }
    assert node_values(sections, "plant_simulator") == {"arm.m1": 310.0, "arm.l1": 3.0, "rate_hz": 500.0,
                                                         "substeps": 3, "arm.m2": 230.0}


def test_load_config_applies_wildcard_and_node_sections(params_file: Callable[[str], Path]) -> None:
    cfg = load_config(params_file(
        "/**:\n  ros__parameters:\n    rate_hz: 500.0\n    use_sim_time: true\n    arm.m2: 230.0\n"
        "    hydraulics:\n      neutral_positions: [1.3, 2.7]\n"
        "ftc_controller:\n  ros__parameters:\n    alpha: 0.9\n    use_sim_time: true\n"
        "/ftc_observer:\n  ros__parameters:\n    substeps: 3\n"
    ))
    assert cfg.model.rate_hz == 500.0 and cfg.model.period_ns == 2_000_000
    assert cfg.model.arm.params.m2 == 230.0
    a3 = 0.9
    a2 = a3 / (2 - a3)
    assert_allclose(cfg.controller.gains[3:6], (a2 * a3 / (2 * a3 - a2), a2, a3), rtol=1e-14)
    assert cfg.observer.substeps == 3


def test_default_config_is_the_papers_set_up(default_config_path: Path) -> None:
    cfg = load_config(default_config_path)
    g = cfg.controller.gains
    assert (g.k1, g.k2, g.k3) == (4.0, 9.0, 4.5)
    assert_allclose((g.a1, g.a2, g.a3), (4 / 7, 2 / 3, 4 / 5), rtol=1e-15)
    og = cfg.observer.gains
    assert (og.l1, og.l2) == (2.0, 5.0)
    assert_allclose((og.sigma1, og.sigma2), (8 / 9, 7 / 9), rtol=1e-15)
    p = cfg.model.arm.params
    assert (p.l1, p.lc1, p.l2, p.lc2, p.I1, p.I2) == (3.2, 1.6, 2.6, 1.3, 516.3, 323.2)
    assert (p.m1, p.m2, p.mp, p.a11, p.a12, p.a21, p.a22, p.h) == (300.0, 220.0, 200.0, 0.4, 0.4, 0.4, 0.4, 0.3)
    hp = cfg.model.hp
    assert (hp.beta_e, hp.Ps, hp.Pr, hp.kq, hp.A1, hp.A2, hp.V10, hp.V20, hp.Ctm) == (
        6.013e8, 1.034e7, 0.0, 4.835e-4, 2.463e-3, 1.455e-3, 7.239e-4, 5.021e-4, 3.0e-12)
    assert hp.kq == pytest.approx(0.61 * 0.023 / math.sqrt(842.0), rel=2e-4)  # kq = Cd w / sqrt(rho)
