"""The stiffness bound of the scenario (config.integrator_stiffness_bound) sits where the simulator's
semi-implicit Euler integrator stops telling the truth: at the bound a 1 kg slave hitting the object
at 20 cm/s feels about the physical impact force v sqrt(k m); beyond the stability limit (four times
the bound's margin) the force is an artefact of the integrator, tens of times the physical one."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from mdteleop.config import Scenario, integrator_stiffness_bound
from mdteleop.sim.runner import run_trial


def _slave_bound(sc: Scenario) -> float:
    w, t = sc.world, sc.top
    b = w.slave_b_n_s_per_m + t.kd_n_s_per_m + t.kd_contact_n_s_per_m + w.damping_n_s_per_m
    return integrator_stiffness_bound(w.slave_mass_kg, b, sc.dt_s, t.kp_n_per_m)


def _unchecked(sc: Scenario, k: float) -> Scenario:
    return sc.model_copy(update={"world": sc.world.model_copy(update={"stiffness_n_per_m": k})})  # no validation


def test_at_the_bound_the_impact_is_physical_beyond_the_stability_limit_it_is_not():
    sc = Scenario()
    k_ok = _slave_bound(sc)
    assert k_ok == pytest.approx((1.0 - 2 * 163.0 * 1e-3) / 1e-6 - 4000.0)  # 670 kN/m at 1 kHz for the defaults
    v = sc.operator.velocity_m_per_s
    physical = v * math.sqrt(k_ok * sc.world.slave_mass_kg)
    peak = run_trial(Scenario.model_validate({"world": {"stiffness_n_per_m": k_ok * 0.999}})).metrics["peak_contact_force_n"]
    assert 0.5 * physical < peak < 1.2 * physical
    k_stable = (4 * sc.world.slave_mass_kg - 2 * 163.0 * sc.dt_s) / sc.dt_s**2 - sc.top.kp_n_per_m  # the stability limit
    k_bad = 1.3 * k_stable
    peak_bad = run_trial(_unchecked(sc, k_bad)).metrics["peak_contact_force_n"]
    assert peak_bad > 10 * v * math.sqrt(k_bad)


@pytest.mark.parametrize("data,flag_free_text", [
    ({"world": {"stiffness_n_per_m": 1e7}}, "world.stiffness_n_per_m 1e+07 N/m exceeds 6.7e+05 N/m"),
    ({"world": {"stiffness_n_per_m": 1e30}}, "world.stiffness_n_per_m 1e+30 N/m exceeds"),
    ({"op": {"k_init_n_per_m": 2e5}}, "op.k_init_n_per_m 200000 N/m exceeds 1.39e+05 N/m"),
    ({"rate_hz": 200.0}, "rate_hz 200 Hz is too low for the slave"),
    ({"top": {"k_max_n_per_m": 5e5}, "world": {"stiffness_n_per_m": 3e5}}, "the largest stiffness the OP may render"),
])
def test_what_the_integrator_cannot_honour_is_refused_naming_the_field(data, flag_free_text):
    with pytest.raises(ValidationError) as e:
        Scenario.model_validate(data)
    assert flag_free_text in str(e.value)


def test_a_higher_rate_admits_a_stiffer_object():
    Scenario.model_validate({"rate_hz": 4000.0, "world": {"stiffness_n_per_m": 1e7}})  # 14.7 MN/m at 4 kHz


@pytest.mark.parametrize("field,value", [("seed", True), ("seed", 1.5), ("op.include_dt", 1), ("top.min_samples", True),
                                         ("op.delay_alpha", True), ("network.reorder", "yes")])
def test_booleans_and_numbers_are_not_interchangeable(field, value):
    section, _, name = field.rpartition(".")
    data = {section: {name: value}} if section else {name: value}
    with pytest.raises(ValidationError):
        Scenario.model_validate(data)
