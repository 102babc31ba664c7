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


def test_local_children_real_time_priority_leaves_the_browser_room(tmp_path):
    """In the one-command demo the OP's loop (the hand's) and the relay (the emulated delay) ask
    for SCHED_FIFO; the TOP, which busy-waits, runs at normal priority beside the browser. The
    argument builders the study's local runs share keep their own choice."""
    import asyncio

    from mdteleop.console import local as L

    assert L.REALTIME_STATIONS == {"op", "relay"}
    assert L.realtime_flags("op") == [] and L.realtime_flags("relay") == [] and L.realtime_flags("top") == ["--no-realtime"]
    assert "--no-realtime" not in L.local_top_args("k.key") + L.local_relay_args("127.0.0.1:9", 0.2)

    spawned = {}

    class Stop(Exception):
        pass

    async def fake_spawn(self, name, args, pattern, pass_fds=()):
        spawned[name] = args
        if name == "op":
            raise Stop
        return None, type("M", (), {"group": staticmethod(lambda i: "5555")})()

    lc = L.LocalConsole(L.Settings(), workdir=tmp_path, keep=False, quiet=True)
    lc._spawn = fake_spawn.__get__(lc)

    class Srv:
        def attach_feed(self, sock):
            sock.close()

        def broadcast(self, msg):
            pass

    lc.server = Srv()

    async def go():
        try:
            await lc._trial()
        except Stop:
            pass

    asyncio.run(go())
    assert "--no-realtime" in spawned["top"]
    assert "--no-realtime" not in spawned["relay"] and "--no-realtime" not in spawned["op"]
