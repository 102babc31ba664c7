"""One long-running ``top`` with only its own flags serves many ``op`` processes, each proposing its
own scenario (protocol v2); a TOP started with scenario flags pins them (issue 7 item 4: a TOP with
another measuring time than the OP's is refused, naming both)."""

from __future__ import annotations

import json

import pytest

from mdteleop.net.mcaplog import read_mcap

from .harness import LOOPBACK


def test_one_top_serves_two_ops_with_different_scenarios(cluster):
    top = cluster.start("top", "top", "--listen", f"{LOOPBACK}:0", "--key", str(cluster.key), "--log",
                        str(cluster.tmp / "top.mcap"))
    port = top.port(r"listening on 127\.0\.0\.1:(\d+)")
    results = []
    for i, flags in enumerate((("--method", "mmt", "--stiffness", "15N/cm", "--seed", "1"),
                               ("--method", "mdt-dt", "--stiffness", "25N/cm", "--seed", "2"))):
        out = cluster.tmp / f"op{i}.json"
        op = cluster.start(f"op{i}", "op", "--connect", f"{LOOPBACK}:{port}", "--key", str(cluster.key), "--json",
                           str(out), "--quiet", *flags)
        assert op.wait(60) == 0, op.stderr
        results.append(json.loads(out.read_text()))
    top.stop()
    sessions = read_mcap(cluster.tmp / "top.mcap", ["/top/session"])["/top/session"]
    assert [s["scenario"]["op"]["method"] for s in sessions] == ["mmt", "mdt-dt"]
    assert [s["scenario"]["world"]["stiffness_n_per_m"] for s in sessions] == [1500.0, 2500.0]
    # each trial measured its own object: the TOP's world was the session's
    assert results[0]["metrics"]["stiffness_estimate_n_per_m"]["0"] == pytest.approx(1500, rel=0.05)
    assert results[1]["metrics"]["stiffness_estimate_n_per_m"]["0"] == pytest.approx(2500, rel=0.05)
    assert all(r["runtime"]["valid"] for r in results)
    kinds = [e["kind"] for e in read_mcap(cluster.tmp / "top.mcap", ["/events"])["/events"]]
    assert kinds.count("established") == 2 and kinds.count("session") == 2


def test_a_top_pinning_another_measuring_time_refuses_the_op(cluster):
    top, port = cluster.top("--measuring-time", "200ms", log=False)
    op = cluster.op(port)
    assert op.wait(60) == 2
    assert op.stderr.strip().splitlines()[-1] == ("op: error: peer refused the connection: measuring_time_s mismatch: "
                                                  "op 0.05, top 0.2")
