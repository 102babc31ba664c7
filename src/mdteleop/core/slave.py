"""Slave (teleoperator robot) control, paper Eq. (2).

Position control tangent to the plane; along the normal
``F_s = sat(F_pd, F_thresh) - F_m``: ``F_pd`` is a PD force tracking the received master
position with the received master velocity as feed-forward (so a constant-velocity
approach has no tracking lag), and ``F_thresh`` caps its normal part while the slave is
in contact. In contact the slave thus applies to the environment the force the operator
applies to the local model (``-F_m``, applied at all times as in Eq. 2), plus at most
``F_thresh``. Away from the surface the cap is not applied, so the slave follows the master freely (Mitra & Niemeyer's MMT
switches to force control only at contact).
"""

from __future__ import annotations

from numba import njit

from mdteleop.core.rendering import saturate3


@njit(cache=True, error_model="numpy")
def slave_force(
    xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
    xrx: float, xry: float, xrz: float, vrx: float, vry: float, vrz: float,
    fmx: float, fmy: float, fmz: float,
    nx: float, ny: float, nz: float, in_contact: bool,
    kp_n_per_m: float, kd_n_s_per_m: float, b_ff_n_s_per_m: float,
    f_thresh_n: float, f_max_n: float,
) -> tuple[float, float, float]:
    """Actuator force on the slave [N] (Eq. 2).

    x_s, v_s: slave position [m] / velocity [m/s]; x_r, v_r: received master position and
    velocity (the reference); F_m: force rendered on the master [N]; n: estimated plane
    normal; ``in_contact``: TOP contact state (cap on). ``b_ff`` compensates the robot's
    own viscous friction along the reference velocity. The total is saturated to
    ``f_max_n``; a non-finite result gives zero force.
    """
    fx = kp_n_per_m * (xrx - xsx) + kd_n_s_per_m * (vrx - vsx) + b_ff_n_s_per_m * vrx
    fy = kp_n_per_m * (xry - xsy) + kd_n_s_per_m * (vry - vsy) + b_ff_n_s_per_m * vry
    fz = kp_n_per_m * (xrz - xsz) + kd_n_s_per_m * (vrz - vsz) + b_ff_n_s_per_m * vrz
    fn = fx * nx + fy * ny + fz * nz
    if in_contact:
        fc = fn
        if fc > f_thresh_n:
            fc = f_thresh_n
        elif fc < -f_thresh_n:
            fc = -f_thresh_n
        dfn = fc - fn
        fx += dfn * nx
        fy += dfn * ny
        fz += dfn * nz
    # force control along the normal: apply what the operator applies to the model
    fmn = fmx * nx + fmy * ny + fmz * nz
    fx -= fmn * nx
    fy -= fmn * ny
    fz -= fmn * nz
    return saturate3(fx, fy, fz, f_max_n)
