"""The simulator's random streams are numpy's, draw for draw (sim.rng)."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from mdteleop.sim import rng as RN


@njit(cache=True)
def _draws(stream, n, uniform, normal):
    for i in range(n):
        uniform[i] = RN.draw_random(stream)
        normal[i] = RN.draw_normal(stream)


# one-word and two-word seeds, the edges of each, and the largest Scenario.seed
SEEDS = [0, 1, 5, 2**32 - 1, 2**32, 123_456_789_012_345, 2**63 + 7, 2**64 - 1]


@pytest.mark.parametrize("seed", SEEDS)
def test_streams_start_where_numpy_spawned_generators_start(seed):
    streams = RN.trial_streams(seed)
    assert streams.shape == (RN.STREAMS, RN.STATE_WORDS) and streams.dtype == np.uint64
    for i, child in enumerate(np.random.SeedSequence(seed).spawn(RN.STREAMS)):
        state = np.random.default_rng(child).bit_generator.state["state"]
        row = [int(w) for w in streams[i]]
        assert ((row[0] << 64) | row[1], (row[2] << 64) | row[3]) == (state["state"], state["inc"])


@pytest.mark.parametrize("seed", [0, 2**32, 2**64 - 1])
def test_draws_equal_numpy_generator_draws(seed):
    # 50,000 normals pass the ziggurat's wedge (~1 %) and tail (~0.03 %) branches many times
    n = 50_000
    stream = RN.trial_streams(seed)[3].copy()
    uniform, normal = np.empty(n), np.empty(n)
    _draws(stream, n, uniform, normal)
    gen = np.random.default_rng(np.random.SeedSequence(seed).spawn(RN.STREAMS)[3])
    expected_u, expected_z = np.empty(n), np.empty(n)
    for i in range(n):
        expected_u[i] = gen.random()
        expected_z[i] = gen.normal()
    assert np.array_equal(uniform, expected_u) and np.array_equal(normal, expected_z)
    assert np.abs(normal).max() > 3.6541528853610088  # the tail branch was taken


def test_generators_are_accepted_too():
    # compiled code shared with drivers that hold Generators (real-time sides, MuJoCo world)
    u, z = np.empty(4), np.empty(4)
    _draws(np.random.default_rng(7), 4, u, z)
    gen = np.random.default_rng(7)
    expected = [(gen.random(), gen.normal()) for _ in range(4)]
    assert list(zip(u, z)) == expected


@pytest.mark.parametrize("bad", [-1, 2**64, 1.5, True, "3"])
def test_bad_seed_is_refused(bad):
    with pytest.raises(ValueError, match="seed"):
        RN.trial_streams(bad)
