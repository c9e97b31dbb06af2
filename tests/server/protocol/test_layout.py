"""The record layout's field sources and the record fill generated from them."""

from __future__ import annotations

import dataclasses

import pytest

from control_core.controllers import TickOutput
from hardware import Feedback
from server.protocol.layout import RECORD_FIELDS, RecordStruct, record_filler


def test_that_every_field_source_names_an_attribute_of_its_object():
    """test that each "feedback.x" / "out.x" source is a field of Feedback / TickOutput"""
    feedback = {f.name for f in dataclasses.fields(Feedback)}
    out = {f.name for f in dataclasses.fields(TickOutput)}
    sources = [f.source for f in RECORD_FIELDS if f.source]
    assert len(sources) == 18
    for src in sources:
        obj, _, attr = src.partition(".")
        assert attr in {"feedback": feedback, "out": out}[obj], src


def test_that_the_generated_fill_copies_exactly_the_fields_of_its_source():
    """test that record_filler("feedback") copies each feedback field into the record and nothing else"""
    fb = Feedback(t_s=1.0, q_rad=0.1, theta_rad=0.2, q_true_rad=0.3, theta_true_rad=0.4, tau_s_true_Nm=0.5,
                  tau_dis_Nm=0.6, tau_env_Nm=0.7)
    rec = RecordStruct()
    record_filler("feedback")(rec, fb)
    want = {"q_rad": 0.1, "theta_rad": 0.2, "q_true_rad": 0.3, "theta_true_rad": 0.4, "tau_s_true_Nm": 0.5,
            "tau_dis_Nm": 0.6, "tau_env_Nm": 0.7}
    for f in RECORD_FIELDS:
        assert getattr(rec, f.name) == want.get(f.name, 0), f.name
    out = TickOutput(q_dot_rad_s=1.5, d2=2.5, sigma=-3.5, tau_s_des_Nm=4.5)
    record_filler("out")(rec, out)
    assert (rec.q_dot_rad_s, rec.d2_hat_rad_s2, rec.sigma, rec.tau_s_des_Nm) == (1.5, 2.5, -3.5, 4.5)
    with pytest.raises(ValueError, match="no record field"):
        record_filler("nothing")
