"""Random streams of a simulated trial as plain state arrays, for the compiled loop.

A trial draws from six streams (channels 0-3, world sensors, operator), defined as
``numpy.random.default_rng(SeedSequence(seed).spawn(6)[i])``: numpy's PCG64 generator
(XSL-RR output, 128-bit LCG) seeded by numpy's SeedSequence. Passing six
``numpy.random.Generator`` objects into compiled code costs ~8 µs each per call (numba
types and unboxes each through Python), and making them ~70 µs per trial (SeedSequence
runs in Python): together more than a tenth of a short trial. Here the same streams are
4-word ``uint64`` arrays (the PCG64 state and increment, high word first) made in
compiled code (:func:`trial_streams`), and :func:`draw_random` / :func:`draw_normal`
give, draw for draw, what ``Generator.random()`` / ``Generator.normal()`` give (numba's
versions of numpy's algorithms: 53-bit doubles, the 256-layer ziggurat); tests compare
the streams against numpy's.

:func:`draw_random` and :func:`draw_normal` also accept a ``numpy.random.Generator`` (and
call its method), so compiled code shared with drivers that hold Generators (the
real-time sides, the MuJoCo world) is written once.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic, overload
from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

STREAMS = 6  # channels 0-3, world sensors, operator (the order of sim.runner)
STATE_WORDS = 4  # state high, state low, increment high, increment low

_U = np.uint64
_S32 = _U(32)
# PCG64's default 128-bit multiplier (numpy pcg64.h, PCG_DEFAULT_MULTIPLIER_128)
_MUL_HI = _U(2549297995355413924)
_MUL_LO = _U(4865540595714422341)
# SeedSequence's hash constants (numpy bit_generator.pyx), 32-bit arithmetic
_INIT_A = 0x43B0D7E5
_MULT_A = 0x931E8875
_INIT_B = 0x8B51F9DD
_MULT_B = 0x58F38DED
_MIX_MULT_L = 0xCA01F9DD
_MIX_MULT_R = 0x4973F715
_POOL = 4
_MASK = 0xFFFFFFFF


@intrinsic
def _mulhi(typingctx, a, b):
    """High 64 bits of the 128-bit product of two uint64.

    As LLVM's 128-bit multiplication (one ``mul`` instruction on x86-64), not four 32-bit
    partial products: exact integer arithmetic either way, so the same bits, at a quarter of
    the multiplications on the chain every draw waits for.
    """
    if a != types.uint64 or b != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)
        p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        return builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))

    return types.uint64(types.uint64, types.uint64), codegen


@njit(cache=True)
def _step(st) -> None:
    """state = state * MULT + inc (mod 2**128), the LCG step of PCG64."""
    s_hi, s_lo = st[0], st[1]
    lo = s_lo * _MUL_LO
    hi = _mulhi(s_lo, _MUL_LO) + s_lo * _MUL_HI + s_hi * _MUL_LO
    new_lo = lo + st[3]
    carry = _U(1) if new_lo < lo else _U(0)
    st[0] = hi + st[2] + carry
    st[1] = new_lo


@njit(cache=True)
def next_uint64(st):
    """Next 64-bit output of a PCG64 stream (step, then XSL-RR of the new state)."""
    _step(st)
    hi, lo = st[0], st[1]
    x = hi ^ lo
    r = hi >> _U(58)
    return (x >> r) | (x << ((_U(64) - r) & _U(63)))


@njit(cache=True)
def next_double(st) -> float:
    """Uniform on [0, 1) from the top 53 bits, as numpy's PCG64 ``next_double``."""
    return float(next_uint64(st) >> _U(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _layer(r):
    """A draw's ziggurat layer, magnitude and value from one 64-bit output ``r``."""
    idx = r & _U(0xFF)
    r >>= _U(8)
    sign = r & _U(1)
    rabs = (r >> _U(1)) & _U(0x000FFFFFFFFFFFFF)
    # rabs < 2**52 and the table's integers too: as int64 they convert and compare exactly as
    # the unsigned value does (numba compares uint64 with int64 through float64), with a
    # signed conversion instead of the longer unsigned one
    x = np.int64(rabs) * wi_double[idx]
    if sign & _U(1):
        x = -x
    return idx, rabs, x


@njit(cache=True)
def _normal_tail(st, idx, rabs, x) -> float:
    """The rest of :func:`_standard_normal` for a draw outside its layer's rectangle (about
    1 draw in 100): the tail (layer 0) or the wedge test, else new draws until one is taken."""
    while True:
        if idx == 0:
            while True:
                xx = -ziggurat_nor_inv_r * np.log1p(-next_double(st))
                yy = -np.log1p(-next_double(st))
                if yy + yy > xx * xx:
                    if (rabs >> _U(8)) & _U(1):
                        return -(ziggurat_nor_r + xx)
                    return ziggurat_nor_r + xx
        elif ((fi_double[idx - 1] - fi_double[idx]) * next_double(st) + fi_double[idx]) < np.exp(-0.5 * x * x):
            return x
        idx, rabs, x = _layer(next_uint64(st))
        if np.int64(rabs) < ki_double[idx]:
            return x


@njit(cache=True)
def _standard_normal(st) -> float:
    """numba's ``random_standard_normal`` (numpy's 256-layer ziggurat) on a PCG64 stream:
    the common case (inside the layer's rectangle) here, the rest in :func:`_normal_tail`."""
    idx, rabs, x = _layer(next_uint64(st))
    if np.int64(rabs) < ki_double[idx]:
        return x
    return _normal_tail(st, idx, rabs, x)


def draw_random(rng) -> float:
    """Uniform draw on [0, 1): ``rng.random()`` of a Generator or a stream state array."""
    return rng.random()


def draw_normal(rng) -> float:
    """Standard normal draw: ``rng.normal()`` of a Generator or a stream state array."""
    return rng.normal()


@overload(draw_random)
def _draw_random(rng):
    if isinstance(rng, types.NumPyRandomGeneratorType):
        return lambda rng: rng.random()
    if isinstance(rng, types.Array) and rng.dtype == types.uint64:
        return lambda rng: next_double(rng)
    return None


@overload(draw_normal)
def _draw_normal(rng):
    if isinstance(rng, types.NumPyRandomGeneratorType):
        return lambda rng: rng.normal()
    if isinstance(rng, types.Array) and rng.dtype == types.uint64:
        # Generator.normal(loc=0, scale=1) computes loc + scale * z: kept for the sign of zero
        return lambda rng: 0.0 + 1.0 * _standard_normal(rng)
    return None


@njit(cache=True)
def _hashmix(value: int, hash_const: int) -> tuple[int, int]:
    value = (value ^ hash_const) & _MASK
    hash_const = (hash_const * _MULT_A) & _MASK
    value = (value * hash_const) & _MASK
    value ^= value >> 16
    return value, hash_const


@njit(cache=True)
def _mix(x: int, y: int) -> int:
    result = (_MIX_MULT_L * x - _MIX_MULT_R * y) & _MASK
    return result ^ (result >> 16)


@njit(cache=True)
def _child_state(seed_lo: int, seed_hi: int, child: int, out) -> None:
    """PCG64 state of ``default_rng(SeedSequence(seed).spawn(n)[child])`` into ``out`` (4,).

    SeedSequence: the entropy is the seed's 32-bit words (one word below 2**32), padded
    with zeros to the pool size because a spawn key follows, then the key ``(child,)``;
    the pool is mixed, four 64-bit words are generated; PCG64 seeds its state and
    increment from them (``pcg64_set_seed``).
    """
    n_words = 2 if seed_hi != 0 else 1
    entropy = np.zeros(_POOL + 1, dtype=np.int64)
    entropy[0] = seed_lo
    if n_words == 2:
        entropy[1] = seed_hi
    entropy[_POOL] = child
    pool = np.zeros(_POOL, dtype=np.int64)
    hc = _INIT_A
    for i in range(_POOL):
        pool[i], hc = _hashmix(entropy[i], hc)
    for i_src in range(_POOL):
        for i_dst in range(_POOL):
            if i_src != i_dst:
                h, hc = _hashmix(pool[i_src], hc)
                pool[i_dst] = _mix(pool[i_dst], h)
    for i_src in range(_POOL, _POOL + 1):
        for i_dst in range(_POOL):
            h, hc = _hashmix(entropy[i_src], hc)
            pool[i_dst] = _mix(pool[i_dst], h)
    # generate_state(4, uint64): eight 32-bit words, little-endian pairs
    hb = _INIT_B
    words = np.zeros(8, dtype=np.uint64)
    for i in range(8):
        v = pool[i % _POOL]
        v = (v ^ hb) & _MASK
        hb = (hb * _MULT_B) & _MASK
        v = (v * hb) & _MASK
        v ^= v >> 16
        words[i] = _U(v)
    seed0 = words[0] | (words[1] << _S32)
    seed1 = words[2] | (words[3] << _S32)
    inc0 = words[4] | (words[5] << _S32)
    inc1 = words[6] | (words[7] << _S32)
    # pcg_setseq_128_srandom_r: state = 0, inc = initseq << 1 | 1, step, state += initstate, step
    out[2] = (inc0 << _U(1)) | (inc1 >> _U(63))
    out[3] = (inc1 << _U(1)) | _U(1)
    out[0] = _U(0)
    out[1] = _U(0)
    _step(out)
    lo = out[1] + seed1
    carry = _U(1) if lo < out[1] else _U(0)
    out[0] = out[0] + seed0 + carry
    out[1] = lo
    _step(out)


@njit(cache=True)
def _trial_streams(seed_lo: int, seed_hi: int, out) -> None:
    for i in range(out.shape[0]):
        _child_state(seed_lo, seed_hi, i, out[i])


def trial_streams(seed: int, n: int = STREAMS) -> np.ndarray:
    """States (n, 4) of the streams ``default_rng(SeedSequence(seed).spawn(n)[i])``.

    ``seed``: an int from 0 to 2**64 - 1 (``Scenario.seed``); row ``i`` is stream ``i``,
    to pass as ``out[i]`` wherever that Generator was passed.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
        raise ValueError(f"seed must be an int from 0 to 2**64 - 1, got {seed!r}")
    out = np.empty((n, STATE_WORDS), dtype=np.uint64)
    seed = int(seed)
    _trial_streams(seed & _MASK, seed >> 32, out)
    return out
