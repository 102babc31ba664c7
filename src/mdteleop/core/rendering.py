"""Proxy (god-object) haptic rendering of a plane, paper Eq. (1).

The proxy equals the master position in free space and its projection onto the plane
inside the object; the rendered force is ``F_m = k (x_proxy - x_m)``, i.e. along the
normal with magnitude ``k * penetration``, plus optional damping on the penetration
rate. The force never pulls (magnitude >= 0), is saturated to the device maximum, and a
non-finite result is replaced by zero so NaN/Inf never reach a device.
"""

from __future__ import annotations

import math

from numba import njit

from mdteleop.core.hints import scale_to_limit


@njit(cache=True, error_model="numpy")
def render_plane(
    xmx: float, xmy: float, xmz: float,
    vmx: float, vmy: float, vmz: float,
    nx: float, ny: float, nz: float, d_m: float,
    k_n_per_m: float, b_n_s_per_m: float, f_max_n: float,
) -> tuple[float, float, float, float]:
    """Force on the master for plane (n, d) (Eq. 1).

    Args: master position x_m [m] and velocity v_m [m/s]; plane unit normal n (out of
    the object) and offset d [m]; stiffness k [N/m]; damping b [N s/m] acting on the
    penetration rate while in contact; device maximum force [N].
    Returns (Fx, Fy, Fz, penetration) with F [N] and penetration = d - n.x_m [m]
    (negative in free space).
    """
    pen = d_m - (nx * xmx + ny * xmy + nz * xmz)
    if not (pen > 0.0):  # free space (and NaN input)
        return 0.0, 0.0, 0.0, pen
    pen_rate = -(nx * vmx + ny * vmy + nz * vmz)
    fn = k_n_per_m * pen + b_n_s_per_m * pen_rate
    if not math.isfinite(fn) or fn < 0.0:
        fn = 0.0  # a surface never pulls; non-finite never reaches the device
    if fn > f_max_n:
        fn = f_max_n
    return fn * nx, fn * ny, fn * nz, pen


# inlined: the slave's, the device's and the TOP's force limits, on the loop's latency chain
@njit(cache=True, error_model="numpy", inline="always")
def saturate3(fx: float, fy: float, fz: float, f_max_n: float) -> tuple[float, float, float]:
    """Scale a force vector to at most ``f_max_n`` [N]; non-finite -> zero."""
    m = math.sqrt(fx * fx + fy * fy + fz * fz)
    if not math.isfinite(m):
        return 0.0, 0.0, 0.0
    return scale_to_limit(fx, fy, fz, m, f_max_n)  # a branch, not a division every tick


@njit(cache=True, error_model="numpy", inline="always")
def limit_force(fx: float, fy: float, fz: float, f_max_n: float) -> tuple[float, float, float]:
    """The force (fx, fy, fz) [N] with a non-finite component replaced by the zero vector and the
    norm limited to ``f_max_n`` [N]: what an actuator or a device may be given (the TOP's output,
    the runtime's device and actuator commands). Compiled and inlined; callable from Python too."""
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        return 0.0, 0.0, 0.0
    # a branch, not a division every tick: what uses the force waits for no limit check
    return scale_to_limit(fx, fy, fz, math.sqrt(fx * fx + fy * fy + fz * fz), f_max_n)
