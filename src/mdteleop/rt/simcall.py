"""Per-tick calls into the simulated operator and world without unboxing a Generator at each call.

``sim.sides`` steps the simulated operator (``OperatorSide.step``) and senses the simulated
world (``RemoteWorld.sense``) with one compiled call per tick, passing the side's
``np.random.Generator``. numba converts a Generator argument at every call (it reads the bit
generator's ctypes function pointers): ~8-9 µs, more than the rest of the call, twice per
networked tick (OP and TOP). Here the Generator is converted once, into a
:class:`GeneratorHandle` (a numba StructRef holding it), whose conversion per call costs ~0.5 µs;
the compiled bodies are the same functions of ``sim.operator`` and ``sim.world``, drawing from
the same Generator object, so the random streams and the results are unchanged (a test
compares both paths tick for tick).

The wrappers are cached on disk like the rest of the compiled code (a StructRef type has
the same name in every process; a jitclass's does not, and would be compiled again at every
start); ``mdteleop.rt.common.warm_up_stations`` loads them before the control loop starts.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.experimental import structref

from mdteleop.sim import operator as O
from mdteleop.sim import world as W


@structref.register
class GeneratorHandleType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class GeneratorHandle(structref.StructRefProxy):
    """A Generator as compiled code holds it (field ``rng``); the Python Generator stays the
    caller's (draws through either advance the same stream)."""

    def __new__(cls, rng):
        return structref.StructRefProxy.__new__(cls, rng)


structref.define_proxy(GeneratorHandle, GeneratorHandleType, ["rng"])


def handle(rng: np.random.Generator) -> GeneratorHandle:
    """The handle of ``rng`` (the same stream: draws through either advance both)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    return GeneratorHandle(rng)


@njit(cache=True, error_model="numpy")
def operator_tick(o_st, o_p, targets, categories, results, perc_buf, h, w_st, w_p, fx, fy, fz, vc, vx, vy, vz, t_s):
    """``sim.sides.OperatorSide.step``'s compiled call, with the Generator in handle ``h``."""
    O.operator_device_tick(o_st, o_p, targets, categories, results, perc_buf, h.rng, w_st[0], w_p[0],
                           fx, fy, fz, vc, vx, vy, vz, t_s)


@njit(cache=True, error_model="numpy")
def sense(w_st, w_p, geom, h, tick, ranges, cam_q, frame):
    """``sim.sides.RemoteWorld.sense``'s compiled call, with the Generator in handle ``h``:
    (x_s [m], v_s [m/s], F_meas [N] components, whether a camera frame is ready)."""
    s = w_st[0]
    fx, fy, fz, ready = W.sense_all(s, w_p[0], geom, h.rng, tick, ranges, cam_q, frame)
    return s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z, fx, fy, fz, ready
