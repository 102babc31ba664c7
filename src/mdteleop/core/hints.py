"""A force limit that stays a branch in compiled code.

``if m > f_max: f *= f_max / m`` is a rare safety branch on a latency-critical path (the
force goes on into an integration, a message, the next station). LLVM turns it into a
select: the division then runs on every tick, and everything that uses the force waits
for the square root, the division and the multiplications before it. ``scale_to_limit``
emits the same comparison and arithmetic as an explicit branch weighted as rarely taken
(LLVM keeps such a branch), so the force goes on at once on the common path; the limit is
still checked on every tick and the values are the same bit for bit (IEEE ``fdiv`` and
``fmul``, as numba emits them). Plain Python calls get the same arithmetic.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic, overload


def scale_to_limit(fx: float, fy: float, fz: float, m: float, f_max: float) -> tuple[float, float, float]:
    """``f`` scaled by ``f_max / m`` when ``m > f_max`` (``m`` its magnitude), else ``f``."""
    if m > f_max:
        s = f_max / m
        return fx * s, fy * s, fz * s
    return fx, fy, fz


@overload(scale_to_limit)
def _scale_to_limit(fx, fy, fz, m, f_max):
    if all(isinstance(a, types.Float) for a in (fx, fy, fz, m, f_max)):
        return lambda fx, fy, fz, m, f_max: _scale_branch(float(fx), float(fy), float(fz), float(m), float(f_max))
    return None


_RARE = 1  # branch weights: taken 1 : 2000 not taken, "predictably not taken" for LLVM
_COMMON = 2000


@intrinsic
def _scale_branch(typingctx, fx, fy, fz, m, f_max):
    if not all(a == types.float64 for a in (fx, fy, fz, m, f_max)):
        return None
    ret = types.UniTuple(types.float64, 3)

    def codegen(context, builder, signature, args):
        x, y, z, mag, lim = args
        over = builder.fcmp_ordered(">", mag, lim)
        entry = builder.block
        then = builder.append_basic_block("limit.scale")
        done = builder.append_basic_block("limit.done")
        br = builder.cbranch(over, then, done)
        br.set_metadata("prof", builder.module.add_metadata(
            ["branch_weights", ir.Constant(ir.IntType(32), _RARE), ir.Constant(ir.IntType(32), _COMMON)]))
        builder.position_at_end(then)
        s = builder.fdiv(lim, mag)
        scaled = [builder.fmul(v, s) for v in (x, y, z)]
        builder.branch(done)
        builder.position_at_end(done)
        out = []
        for v, sv in zip((x, y, z), scaled):
            phi = builder.phi(v.type)
            phi.add_incoming(v, entry)
            phi.add_incoming(sv, then)
            out.append(phi)
        return context.make_tuple(builder, ret, out)

    return ret(fx, fy, fz, m, f_max), codegen


