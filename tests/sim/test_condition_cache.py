"""build_params' per-condition cache: a cached record is the one a fresh build gives, for a
change of any single field of the scenario, and every call returns new arrays."""

import typing

import numpy as np
import pytest
from pydantic import ValidationError

from mdteleop.config import Scenario
from mdteleop.sim import runner as R

SECTIONS = ("network", "op", "top", "world", "operator")


def _fresh(sc: Scenario) -> dict:
    saved = dict(R._CONDITION_CACHE)
    R._CONDITION_CACHE.clear()
    try:
        return R.build_params(sc)
    finally:
        R._CONDITION_CACHE.clear()
        R._CONDITION_CACHE.update(saved)


def _same(a: dict, b: dict) -> bool:
    return (all(a[k].tobytes() == b[k].tobytes() for k in ("op", "top", "world", "operator", "targets", "true_k"))
            and all(x.tobytes() == y.tobytes() for x, y in zip(a["channels"], b["channels"]))
            and a["start"] == b["start"])


def _candidates(model, name: str, value):
    """Other values of one field to try (the first that validates is used)."""
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, (int, float)):
        return [value * 1.1 + 0.001, value * 0.9, value + 1, value * 0.5]
    if isinstance(value, (tuple, list)) and value and all(isinstance(v, (int, float)) for v in value):
        return [[v * 1.1 + 0.001 for v in value], [0.0, 0.6, 0.8]]
    ann = type(model).model_fields[name].annotation
    return [v for v in typing.get_args(ann) if isinstance(v, str) and v != value]


def _variants():
    base = Scenario()
    yield "rate_hz", Scenario(rate_hz=2000.0)
    # Δt (in the OP's record) is the TOP's measuring time in the measured scene only
    yield "top.measuring_time_s (measured scene)", Scenario.model_validate(
        {"world": {"scene": "measured"}, "top": {"measuring_time_s": base.top.measuring_time_s * 2}})
    for section in SECTIONS:
        model = getattr(base, section)
        for name, value in model.__dict__.items():
            for cand in _candidates(model, name, value):
                try:
                    sc = Scenario.model_validate({**base.model_dump(), section: {**model.model_dump(), name: cand}})
                except ValidationError:
                    continue
                yield f"{section}.{name}", sc
                break


VARIANTS = list(_variants())


def test_most_fields_of_every_section_are_varied():
    sections = {name.split(".")[0] for name, _ in VARIANTS if "." in name}
    assert sections == set(SECTIONS)
    assert len(VARIANTS) >= 70, len(VARIANTS)


@pytest.mark.parametrize(("field", "sc"), VARIANTS, ids=[n for n, _ in VARIANTS])
def test_a_changed_field_is_never_served_from_the_cache_of_the_base(field, sc):
    R.build_params(Scenario())  # the base scenario's records are cached
    cached = R.build_params(sc)
    assert _same(cached, _fresh(sc)), field
    # and the cache still serves the base its own records
    assert _same(R.build_params(Scenario()), _fresh(Scenario()))


def test_signed_zero_is_a_different_condition():
    plus = Scenario.model_validate({"world": {"offset_m": 0.0}})
    minus = Scenario.model_validate({"world": {"offset_m": -0.0}})
    a, b = R.build_params(plus), R.build_params(minus)
    assert a["world"].tobytes() != b["world"].tobytes()
    assert b["world"].tobytes() == _fresh(minus)["world"].tobytes()


def test_every_call_returns_new_arrays():
    sc = Scenario()
    a = R.build_params(sc)
    a["top"][0]["cmd_age_ref_s"] = 123.0  # as the runtime sets it
    a["targets"][0, 0] = 99.0
    b = R.build_params(sc)
    assert b["top"][0]["cmd_age_ref_s"] == -1.0
    assert b["targets"][0, 0] != 99.0
    assert all(not np.shares_memory(a[k], b[k]) for k in ("op", "top", "world", "operator", "targets", "true_k"))


def test_the_cache_is_bounded():
    for i in range(R.CONDITION_CACHE_MAX + 10):
        R.build_params(Scenario.model_validate({"network": {"delay_s": 0.001 * (i + 1)}}))
        assert len(R._CONDITION_CACHE) <= R.CONDITION_CACHE_MAX
