"""``mdteleop console``'s settings: the methods offered, what a change restarts (never the TOP)."""

import pytest

from mdteleop.console.local import Settings


def test_settings_offer_the_three_methods_and_a_change_restarts_only_the_relay_for_a_new_delay():
    base = Settings.checked({"method": "mmt"})
    for m in ("mdt", "mdt-dt"):
        new = Settings.checked({"method": m, "limit_cm": 3.0, "stiffness_n_per_cm": 5.0, "prior_n_per_cm": 1.0})
        assert base.restarts(new) == set()  # the next OP proposes its session: the TOP stays up
        assert ("limit 3 cm" in new.label()) and "MDT" in new.label()
    assert "limit" not in base.label()
    assert base.restarts(Settings.checked({"method": "mmt", "delay_ms": 400.0})) == {"relay"}
    with pytest.raises(ValueError, match="method 'xyz'"):
        Settings.checked({"method": "xyz"})
    with pytest.raises(ValueError, match="delay_ms"):
        Settings.checked({"delay_ms": float("nan")})


def test_local_children_real_time_priority_leaves_the_browser_room():
    """In the one-command demo the OP's loop (the hand's) and the relay (the emulated delay) ask
    for SCHED_FIFO; the TOP, which busy-waits, runs at normal priority beside the browser."""
    from mdteleop.console.local import REALTIME_STATIONS, local_relay_args, local_top_args, realtime_flags

    assert REALTIME_STATIONS == {"op", "relay"}
    assert "--no-realtime" in local_top_args("k.key", "--camera", "sim")
    relay = local_relay_args("127.0.0.1:9", 0.2)
    assert "--no-realtime" not in relay and relay[relay.index("--delay-forward") + 1] == "100ms"
    assert realtime_flags("op") == [] and realtime_flags("top") == ["--no-realtime"]
