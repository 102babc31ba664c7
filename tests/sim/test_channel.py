import numpy as np

from mdteleop.core.messages import MSG_LEN
from mdteleop.sim.channel import ChannelBuffers, channel_deliver, channel_params, channel_send, channel_take


def _run(params, n=20000, seed=0, send_every=1):
    b = ChannelBuffers(params)
    rng = np.random.default_rng(seed)
    inbox = np.zeros((64, MSG_LEN))
    got = []  # (deliver tick, seq)
    row = np.zeros((1, MSG_LEN))
    horizon = n + b.wheel.shape[0]
    for k in range(horizon):  # as the runner: a tick's deliveries, then its sends
        m = channel_deliver(b.st, b.wheel, b.count, k, inbox, 0)
        got += [(k, int(inbox[i, 1])) for i in range(m)]
        if k < n and k % send_every == 0:
            row[0, 1] = k
            channel_send(b.p, b.st, b.wheel, b.count, rng, k, row, 0)
    return b, np.array(got)


def test_fixed_delay_is_exact_in_ticks():
    b, got = _run(channel_params(0.1, 0.001), n=500)
    assert np.all(got[:, 0] - got[:, 1] == 100)
    assert b.st[0]["sent"] == 500 and b.st[0]["delivered"] == 500


def test_zero_delay_is_one_tick_never_a_wheel_turn():
    _, got = _run(channel_params(0.0, 0.001), n=500)
    assert np.all(got[:, 0] - got[:, 1] == 1)
    # a small delay with jitter: draws below one tick are one tick, in FIFO order
    b, got = _run(channel_params(0.003, 0.001, jitter_s=0.002), n=20000)
    lat = got[:, 0] - got[:, 1]
    assert lat.min() == 1 and lat.max() < 16 and np.all(np.diff(got[:, 1]) > 0)
    assert len(got) == 20000 and b.st[0]["overflow"] == 0


def test_jitter_without_reordering_keeps_order_and_with_reordering_does_not():
    b, fifo = _run(channel_params(0.05, 0.001, jitter_s=0.005))
    assert np.all(np.diff(fifo[:, 1]) > 0)
    # FIFO bunches packets behind a late one: they spill into later slots, none is dropped
    assert len(fifo) == 20000 and b.st[0]["overflow"] == 0
    lat = fifo[:, 0] - fifo[:, 1]
    assert 50 < lat.mean() < 56 and lat.std() < 5  # a running maximum: later and narrower
    _, reo = _run(channel_params(0.05, 0.001, jitter_s=0.005, reorder=True))
    lat = reo[:, 0] - reo[:, 1]
    assert np.any(np.diff(reo[:, 1]) < 0)
    assert abs(lat.mean() - 50) < 0.5 and abs(lat.std() - 5) < 0.5


def test_independent_loss_rate_and_duplication():
    b, got = _run(channel_params(0.01, 0.001, loss=0.2, duplicate=0.05), n=20000)
    s = b.st[0]
    assert abs(s["lost"] / s["sent"] - 0.2) < 0.015
    assert abs(s["duplicated"] / (s["sent"] - s["lost"]) - 0.05) < 0.01
    assert s["overflow"] == 0 and len(got) == s["sent"] - s["lost"] + s["duplicated"]


def test_bursty_loss_keeps_mean_and_makes_bursts():
    b, got = _run(channel_params(0.01, 0.001, loss=0.1, burst=True, burst_len=8.0), n=40000)
    s = b.st[0]
    assert abs(s["lost"] / s["sent"] - 0.1) < 0.03
    seqs = set(got[:, 1])
    lost = np.array([k not in seqs for k in range(40000)])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]
    assert runs.mean() > 4.0  # independent loss at 10 % would give ~1.1


def test_same_seed_same_decisions():
    _, a = _run(channel_params(0.02, 0.001, jitter_s=0.003, loss=0.1, reorder=True), n=3000, seed=7)
    _, b = _run(channel_params(0.02, 0.001, jitter_s=0.003, loss=0.1, reorder=True), n=3000, seed=7)
    _, c = _run(channel_params(0.02, 0.001, jitter_s=0.003, loss=0.1, reorder=True), n=3000, seed=8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_trial_packet_counts_are_distinct_packets_and_every_loss():
    """The metrics count packets as the networked OP does: received = distinct packets
    (duplicate copies excluded), lost = everything that did not arrive except what is still
    in flight when the trial ends."""
    from mdteleop.config import Scenario
    from mdteleop.sim.runner import run_trial

    sc = Scenario.model_validate({"max_duration_s": 2.0, "network": {
        "delay_s": 0.2, "jitter_s": 0.005, "loss": 0.1, "duplicate": 0.1}})
    pk = run_trial(sc).metrics["packets"]
    for name in ("commands", "telemetry"):
        c = pk[name]
        in_flight = c["sent"] - c["lost"] - c["received"]
        assert 0 <= in_flight <= 0.1 * 1000 + 20  # about one one-way delay of packets at 1 kHz
        assert c["duplicated"] > 50 and c["overflow"] == 0
        assert abs(c["lost"] / c["sent"] - 0.1) < 0.03


def test_rows_taken_in_place_stay_valid_while_the_tick_sends():
    """channel_take hands out the slot's rows without a copy: every send of the same tick, with
    any delay and with every slot of the wheel full (spilling as far as it can), must land
    elsewhere, so the rows read in place are those delivered."""
    b = ChannelBuffers(channel_params(0.004, 0.001, jitter_s=0.003, duplicate=0.3), slot_capacity=2)
    rng = np.random.default_rng(3)
    row = np.zeros((1, MSG_LEN))
    w = b.wheel.shape[0]
    for k in range(6 * w):
        slot, n = channel_take(b.st, b.wheel, b.count, k)
        before = b.wheel[slot, :n].copy()
        for j in range(5):  # more than the wheel holds per tick: the spill reaches its end
            row[0, 1] = 10 * k + j
            channel_send(b.p, b.st, b.wheel, b.count, rng, k, row, 0)
        assert b.count[slot] == 0
        np.testing.assert_array_equal(b.wheel[slot, :n], before)
        assert all(0 <= (k - r[1] // 10) < w for r in before)
    assert b.st[0]["overflow"] > 0  # the spill did run to the last slot


def test_reserved_rows_written_in_place_are_delivered_as_sent_rows():
    """channel_reserve + writing the row where it says (what the simulator's stations do) gives
    the deliveries, counters and draws of channel_send, with loss, duplicates, jitter, overflow."""
    from mdteleop.sim.channel import channel_reserve

    p = channel_params(0.02, 0.001, jitter_s=0.004, reorder=True, loss=0.1, duplicate=0.1, burst=True)
    sent, reserved = ChannelBuffers(p, slot_capacity=2), ChannelBuffers(p, slot_capacity=2)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    inbox = np.zeros((8, MSG_LEN))
    row = np.zeros((1, MSG_LEN))
    got_a, got_b = [], []
    for k in range(5000):
        n = channel_deliver(sent.st, sent.wheel, sent.count, k, inbox, 0)
        got_a += [tuple(inbox[i, :3]) for i in range(n)]
        n = channel_deliver(reserved.st, reserved.wheel, reserved.count, k, inbox, 0)
        got_b += [tuple(inbox[i, :3]) for i in range(n)]
        for m in range(3):  # three packets a tick into two rows a slot: some spill, some overflow
            row[0, :3] = (k, m, k * 0.5)
            channel_send(sent.p, sent.st, sent.wheel, sent.count, rng_a, k, row, 0)
            s0, r0, s1, r1 = channel_reserve(reserved.p, reserved.st, reserved.wheel, reserved.count, rng_b, k)
            for s, r in ((s0, r0), (s1, r1)):
                if r >= 0:
                    reserved.wheel[s, r, :] = row[0]
    assert got_a == got_b and len(got_a) > 5000
    assert sent.st[0].tolist() == reserved.st[0].tolist()
    st = dict(zip(sent.st.dtype.names, sent.st[0].tolist()))
    assert st["lost"] > 0 and st["duplicated"] > 0 and st["overflow"] > 0
    assert rng_a.random() == rng_b.random()
