"""Tests of control_core.approach: the approach move, its settings and the phase logic."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from control_core.approach import PHASE_CODES, PHASES, SMOOTHSTEP9_PEAKS, Approach, ApproachSettings, Move
from control_core.params import NominalModel, ParameterError
from control_core.references import Constant

T = 1.0 / 2000.0


def _sampled(m: Move, pad_s: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(m.t0_s - 0.1, m.t0_s + m.duration_s + pad_s, min(T / 4, m.duration_s / 4000))
    return t, np.array([m.at(x) for x in t])


@pytest.mark.parametrize("distance", [1.0, -2.0, 0.2, 0.01, 1e-6])
def test_move_keeps_velocity_acceleration_and_jerk_within_the_limits(distance: float) -> None:
    """test that a move of any length starts and ends at rest at its end points, its peaks stay
    within v_max, a_max and j_max, and each derivative is the time derivative of the one before"""
    v_max, a_max, j_max = 1.0, 4.0, 40.0
    m = Move(-0.5, -0.5 + distance, 2.0, v_max, a_max, j_max)
    t, r = _sampled(m)
    assert r[0, 0] == -0.5 and r[-1, 0] == pytest.approx(-0.5 + distance, abs=1e-12)
    assert np.all(r[0, 1:] == 0) and np.all(r[-1, 1:] == 0)
    peaks = np.abs(r[:, 1:4]).max(axis=0)
    assert peaks[0] <= v_max * (1 + 1e-9) and peaks[1] <= a_max * (1 + 1e-9) and peaks[2] <= j_max * (1 + 1e-9)
    # the binding limit is reached (the move is as fast as the limits allow)
    assert max(peaks[0] / v_max, peaks[1] / a_max, peaks[2] / j_max) == pytest.approx(1.0, rel=2e-3)
    for k in range(4):
        scale = max(np.abs(r[:, k + 1]).max(), 1e-12)
        assert np.abs(np.gradient(r[:, k], t) - r[:, k + 1]).max() < 2e-3 * scale + 1e-9, k
    # monotonic: never overshoots its end
    assert np.all(np.diff(r[:, 0]) * math.copysign(1, distance) >= -1e-12)  # rounding only


def test_move_duration_follows_the_cruise_formula() -> None:
    """test that a long move cruises at v_max and lasts D/v_max plus one ramp time"""
    m = Move(0.0, 3.0, 0.0, 1.0, 4.0, 40.0)
    s1, s2, _ = SMOOTHSTEP9_PEAKS
    ta = max(1.0 * s1 / 4.0, math.sqrt(1.0 * s2 / 40.0))
    assert m.v == 1.0 and m.duration_s == pytest.approx(3.0 + ta)
    assert m.at(m.duration_s / 2)[1] == pytest.approx(1.0)
    assert Move(1.0, 1.0, 0.0, 1.0, 4.0, 40.0).duration_s == 0.0


@pytest.mark.parametrize("field,value", [("v_max_rad_s", 0.0), ("a_max_rad_s2", -1.0), ("j_max_rad_s3", math.nan),
                                         ("settle_s", math.inf), ("engage_rate_Nm_s", True),
                                         ("engage_s", 2.0), ("contact_force_Nm", 5.0), ("enabled", 1)])
def test_settings_refuse_bad_values_naming_the_field(field: str, value: object) -> None:
    """test that ApproachSettings refuses zero, negative, non-finite, boolean-as-number and
    out-of-range values with a ParameterError naming the field"""
    with pytest.raises(ParameterError, match=field.split("_")[0]):
        replace(ApproachSettings(), **{field: value})


def test_contact_speed_keeps_the_impact_below_the_set_force() -> None:
    """test that the contact speed is F_max/sqrt(k_e J_l), capped by v_max"""
    n = NominalModel()
    s = ApproachSettings()
    v = s.contact_speed_rad_s(n)
    assert v == pytest.approx(s.impact_force_max_Nm / math.sqrt(s.contact_stiffness_Nm_rad * n.J_l))
    assert v * math.sqrt(s.contact_stiffness_Nm_rad * n.J_l) == pytest.approx(s.impact_force_max_Nm)
    assert replace(s, v_max_rad_s=0.1).contact_speed_rad_s(n) == 0.1


def _follow(ap: Approach, q0: float, tau0: float, *, ticks: int, wall_at: float | None = None,
            k_contact: float = 56.0) -> list[str]:
    """Tick ``ap`` with measurements that follow its reference exactly (a perfect
    controller), a wall at ``wall_at`` turning further travel into spring torque."""
    phases = []
    q, tau = q0, tau0
    for i in range(ticks):
        t = i * T
        r = ap.reference.at(t)[0]
        if ap.stack_mode == "position":
            q_prev = q
            q = r
            tau = tau0
            if wall_at is not None and q > wall_at:
                tau = tau0 + k_contact * (q - wall_at)
                q = wall_at
            qd = (q - q_prev) / T if i else 0.0
        else:
            tau, qd = r, 0.0
        ap.changed = False
        if ap.update(t, q, qd, tau):
            phases.append("started")
            break
        phases.append(ap.phase)
    return phases


def test_position_approach_moves_settles_then_starts() -> None:
    """test that a position approach moves from the link's angle to the start, settles for
    settle_s and then says start, with the phases in order and the progress reaching 1"""
    s = ApproachSettings()
    ap = Approach(s, NominalModel(), "position", 0.0, -1.0, 0.0, start_position_rad=0.0)
    assert ap.phase == "move" and isinstance(ap.reference, Move) and ap.reference.end == 0.0
    phases = _follow(ap, -1.0, 0.0, ticks=20000)
    assert phases[-1] == "started"
    seen = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]
    assert seen == ["move", "settle", "started"]
    settle_ticks = phases.count("settle")
    assert settle_ticks == pytest.approx(s.settle_s / T, abs=2)
    assert ap.progress == 1.0 and ap.phase == "run"
    assert len(phases) * T == pytest.approx(ap.reference.duration_s + s.settle_s, abs=2 * T)


def test_position_approach_fails_when_the_link_does_not_settle() -> None:
    """test that a link that never reaches the start makes the approach fail after the settle
    timeout, naming the error, and hold where the link is"""
    s = replace(ApproachSettings(), settle_timeout_s=0.5)
    ap = Approach(s, NominalModel(), "position", 0.0, 0.0, 0.0, start_position_rad=0.1)
    dur = ap.reference.duration_s
    for i in range(int((dur + 1.0) / T)):
        assert not ap.update(i * T, 0.05, 0.0, 0.0)
    assert ap.phase == "failed" and "did not settle" in ap.error and "+0.0500" not in ap.error
    assert isinstance(ap.reference, Constant) and ap.reference.at(0)[0] == 0.05


def test_start_outside_the_limits_fails_at_once() -> None:
    """test that a start outside the position limits fails before anything moves"""
    ap = Approach(ApproachSettings(), NominalModel(), "position", 0.0, 0.0, 0.0, start_position_rad=2.0,
                  q_limits_rad=(-1.0, 1.0))
    assert ap.phase == "failed" and "outside the position limits" in ap.error


def test_force_approach_seeks_contact_at_the_contact_speed_then_ramps_the_force() -> None:
    """test that a force experiment starting at 2 N·m moves towards the contact no faster than
    the contact speed, switches to force control once the spring torque rose by
    contact_force_Nm, ramps the force to its start, settles and starts"""
    s = ApproachSettings()
    n = NominalModel()
    ap = Approach(s, n, "force", 0.0, -0.5, 0.0, start_force_Nm=2.0)
    assert ap.needs_contact and ap.phase == "move" and ap.target == -0.5  # at rest where it is, first
    phases = _follow(ap, -0.5, 0.0, ticks=40000, wall_at=0.0)
    assert phases[-1] == "started"
    seen = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]
    assert seen == ["settle", "contact", "force", "started"]  # a move of length 0 is settled at once
    # the contact move, once it began: no faster than the contact speed
    ap2 = Approach(s, n, "force", 0.0, -0.5, 0.0, start_force_Nm=2.0)
    _follow(ap2, -0.5, 0.0, ticks=int(1.5 * s.settle_s / T))
    assert ap2.phase == "contact" and ap2.stack_mode == "position"
    peak_v = max(abs(ap2.reference.at(t)[1]) for t in np.arange(0, ap2.reference.duration_s + 1, 0.01))
    assert peak_v == pytest.approx(s.contact_speed_rad_s(n), rel=1e-3)
    assert ap.stack_mode == "force" and ap.reference.end == 2.0
    assert ap.target == pytest.approx(0.0)


def test_force_approach_without_contact_fails_after_the_travel() -> None:
    """test that no contact within contact_travel_max_rad fails the approach naming it"""
    s = replace(ApproachSettings(), contact_travel_max_rad=0.2)
    ap = Approach(s, NominalModel(), "force", 0.0, 0.0, 0.0, start_force_Nm=-1.0)
    phases = _follow(ap, 0.0, 0.0, ticks=40000)
    assert "contact" in phases
    assert phases[-1] == "failed" and "no contact within 0.200 rad" in ap.error


def test_phase_codes_are_the_record_layouts() -> None:
    """test that the phase names and codes are those the record layout documents"""
    from server.protocol.layout import FIELD_DOCS

    assert [PHASE_CODES[p] for p in PHASES] == list(range(len(PHASES)))
    doc = FIELD_DOCS["phase"]
    for name, code in PHASE_CODES.items():
        assert f"{code} {name}" in doc, (name, doc)
