"""Arm control of the MuJoCo world: the TOP station's Cartesian force -> joint torques.

The TOP station (``stations.top.top_step``, Eq. 2) computes a force ``F_cmd`` [N] on the
tool point for the scenario's slave, a point of mass ``m_s`` with viscous friction ``b_s``
(``world.slave_mass_kg``, ``world.slave_b_n_s_per_m``); its gains are designed for that
slave. The arm is made to be that slave at its tool point by operational-space control
(Khatib 1987) with inertia shaping (impedance control with force feedback, Hogan 1985;
Ott, *Cartesian Impedance Control of Redundant and Flexible-Joint Robots*, 2008):

* translation: desired acceleration ``a_p = (F_cmd + F_ext - b_s v) / m_s``, with
  ``F_ext`` the contact force the wrist sensor measures (load-compensated, the reading
  the station gets), so that ``m_s x'' = F_cmd + F_ext - b_s v`` as in the built-in world
  and the arm presses on the object with the force the station commands (Eq. 2 holds at
  rest: ``F_ext = -F_cmd``);
* orientation: the tool held pointing down (``a_r = K_r e_r - D_r w``), so the distance
  sensors' rays keep the directions of the station's sensor geometry;
* ``tau = J^T Lambda (a - J' q') + h(q, q') - J_p^T F_ext + N^T tau_0``: ``Lambda`` the
  6x6 operational-space inertia at the tool point, ``h`` gravity, Coriolis and centrifugal
  torques (MuJoCo's ``qfrc_bias``: gravity compensation), ``N^T`` the dynamically
  consistent null-space projector and ``tau_0 = M (K_n (q_0 - q) - D_n q')`` the posture
  task holding the redundant arm near its start configuration;
* joint limits: within ``LIMIT_MARGIN_RAD`` of a limit a spring-damper pushes the joint
  back (outside the projector: the limit wins over the task), and MuJoCo's joint-limit
  constraints stop it at the limit;
* torque limits: each torque is clipped to the LWR's maximum (176/176/100/100/100/38/38
  N m); the clipped ticks are counted.

All in one compiled function per tick (``osc_torques``), on MuJoCo's arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

KR = 900.0  # orientation stiffness [1/s^2] (30 rad/s, an engineering choice: holds the rays within 0.1 deg)
DR = 60.0  # orientation damping [1/s] (critical)
KN = 25.0  # posture stiffness [1/s^2]
DN = 10.0  # posture damping [1/s] (critical)
LIMIT_MARGIN_RAD = math.radians(5.0)
K_LIMIT = 2000.0  # joint-limit spring [N m / rad] (35 N m at the limit itself)
D_LIMIT = 40.0  # joint-limit damper [N m s / rad]
LAMBDA_EPS = 1e-6  # regularisation of the operational-space inertia's inverse (singularities)

CTRL_PARAMS_LEN = 11
# gains vector layout: m_s, b_s, kr, dr, kn, dn, margin, k_lim, d_lim, eps, brake (1: joint braking)
BRAKE_D = 30.0  # joint damping of the brake [N m s / rad]


def control_params(slave_mass_kg: float, slave_b_n_s_per_m: float) -> np.ndarray:
    """The controller's parameter vector for a slave of this mass [kg] and friction [N s/m]."""
    return np.array([slave_mass_kg, slave_b_n_s_per_m, KR, DR, KN, DN, LIMIT_MARGIN_RAD, K_LIMIT, D_LIMIT,
                     LAMBDA_EPS, 0.0])


@njit(cache=True, error_model="numpy")
def osc_torques(p: np.ndarray, mass: np.ndarray, jac: np.ndarray, jdot_qd: np.ndarray, bias: np.ndarray,
                q: np.ndarray, qd: np.ndarray, q0: np.ndarray, q_lim: np.ndarray, tau_max: np.ndarray,
                rot: np.ndarray, rot_des: np.ndarray, f_cmd: np.ndarray, f_ext: np.ndarray,
                tau: np.ndarray) -> int:
    """Joint torques [N m] into ``tau`` (n,) for one tick; returns the number of clipped joints.

    ``mass`` (n, n) joint-space inertia; ``jac`` (6, n) tool-point Jacobian (translation
    rows first); ``jdot_qd`` (6,) its time derivative times ``qd``; ``bias`` (n,) gravity
    and velocity torques; ``q``, ``qd`` joint positions [rad] and velocities [rad/s];
    ``q0`` posture; ``q_lim`` (n,) symmetric joint limits [rad]; ``tau_max`` (n,) torque
    limits [N m]; ``rot``/``rot_des`` (3, 3) tool orientation and its target; ``f_cmd``
    the station's force [N]; ``f_ext`` the measured contact force on the tool [N].
    ``p`` see :func:`control_params`; ``p[10] != 0`` brakes: gravity compensation and
    joint damping only.
    """
    n = q.shape[0]
    if p[10] != 0.0:
        for i in range(n):
            tau[i] = bias[i] - BRAKE_D * qd[i]
    else:
        m_s, b_s, kr, dr, kn, dn = p[0], p[1], p[2], p[3], p[4], p[5]
        minv = np.linalg.inv(mass)
        v = jac @ qd
        a = np.zeros(6)
        for i in range(3):
            a[i] = (f_cmd[i] + f_ext[i] - b_s * v[i]) / m_s
        # orientation error 0.5 sum_i r_i x rd_i (columns)
        for c in range(3):
            r0, r1, r2 = rot[0, c], rot[1, c], rot[2, c]
            d0, d1, d2 = rot_des[0, c], rot_des[1, c], rot_des[2, c]
            a[3] += 0.5 * (r1 * d2 - r2 * d1)
            a[4] += 0.5 * (r2 * d0 - r0 * d2)
            a[5] += 0.5 * (r0 * d1 - r1 * d0)
        for i in range(3):
            a[3 + i] = kr * a[3 + i] - dr * v[3 + i]
        jmj = jac @ minv @ jac.T
        for i in range(6):
            jmj[i, i] += p[9]
        lam = np.linalg.inv(jmj)
        f6 = lam @ (a - jdot_qd)
        tq = jac.T @ f6
        for i in range(n):
            tq[i] += bias[i] - (jac[0, i] * f_ext[0] + jac[1, i] * f_ext[1] + jac[2, i] * f_ext[2])
        # null space: tau_0 = M (kn (q0 - q) - dn qd), projected by N^T = I - J^T Lambda J M^-1
        acc0 = np.empty(n)
        for i in range(n):
            acc0[i] = kn * (q0[i] - q[i]) - dn * qd[i]
        t0 = mass @ acc0
        proj = jac.T @ (lam @ (jac @ (minv @ t0)))
        for i in range(n):
            tq[i] += t0[i] - proj[i]
        for i in range(n):
            tau[i] = tq[i]
    # joint limits: a spring-damper inside the margin, outside the projector
    margin, kl, dl = p[6], p[7], p[8]
    for i in range(n):
        hi = q_lim[i] - margin
        if q[i] > hi:
            tau[i] += -kl * (q[i] - hi) - (dl * qd[i] if qd[i] > 0.0 else 0.0)
        elif q[i] < -hi:
            tau[i] += kl * (-hi - q[i]) - (dl * qd[i] if qd[i] < 0.0 else 0.0)
    clipped = 0
    for i in range(n):
        if not math.isfinite(tau[i]):
            tau[i] = 0.0
            clipped += 1
        elif tau[i] > tau_max[i]:
            tau[i] = tau_max[i]
            clipped += 1
        elif tau[i] < -tau_max[i]:
            tau[i] = -tau_max[i]
            clipped += 1
    return clipped
