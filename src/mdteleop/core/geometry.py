"""Plane geometry: plane coordinates, ray casting and least-squares plane fitting.

A plane is ``n . x = d`` with a unit normal ``n`` pointing out of the object into free
space; points with ``n . x < d`` are inside the object, and their *penetration* is
``d - n . x`` [m]. Plane coordinates ``u = (u1, u2)`` [m] are the coordinates of the
orthogonal projection of a point in an in-plane orthonormal basis ``(e1, e2)`` with
origin ``d n``. The basis is a deterministic function of ``n`` (see ``plane_basis``), so
the OP and the TOP agree on plane coordinates given the same plane.

All functions are compiled with numba and work on scalars or small float64 arrays; they
run unchanged as plain Python (``func.py_func``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def normalize3(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Unit vector of (x, y, z); (0, 0, 1) for a zero or non-finite vector."""
    n = math.sqrt(x * x + y * y + z * z)
    if not (n > 1e-300) or not math.isfinite(n):
        return 0.0, 0.0, 1.0
    return x / n, y / n, z / n


@njit(cache=True, error_model="numpy")
def plane_basis(nx: float, ny: float, nz: float) -> tuple[float, float, float, float, float, float]:
    """In-plane orthonormal basis (e1, e2) for unit normal n, right-handed: e1 x e2 = n.

    e1 is the world x axis projected onto the plane when n is not close to x, otherwise
    the projected y axis; for n = (0, 0, 1) this gives e1 = x, e2 = y.
    """
    if abs(nx) < 0.9:
        ax, ay, az = 1.0, 0.0, 0.0
    else:
        ax, ay, az = 0.0, 1.0, 0.0
    dot = ax * nx + ay * ny + az * nz
    e1x, e1y, e1z = normalize3(ax - dot * nx, ay - dot * ny, az - dot * nz)
    # e2 = n x e1
    e2x = ny * e1z - nz * e1y
    e2y = nz * e1x - nx * e1z
    e2z = nx * e1y - ny * e1x
    return e1x, e1y, e1z, e2x, e2y, e2z


@njit(cache=True, error_model="numpy")
def plane_coords(
    px: float, py: float, pz: float, nx: float, ny: float, nz: float, d: float
) -> tuple[float, float]:
    """Plane coordinates (u1, u2) [m] of point p on plane (n, d)."""
    e1x, e1y, e1z, e2x, e2y, e2z = plane_basis(nx, ny, nz)
    return plane_coords_in(px, py, pz, nx, ny, nz, d, e1x, e1y, e1z, e2x, e2y, e2z)


@njit(cache=True, error_model="numpy")
def plane_coords_in(
    px: float, py: float, pz: float, nx: float, ny: float, nz: float, d: float,
    e1x: float, e1y: float, e1z: float, e2x: float, e2y: float, e2z: float,
) -> tuple[float, float]:
    """``plane_coords`` with the basis ``plane_basis(n)`` given (a fixed plane's, computed once)."""
    ox, oy, oz = d * nx, d * ny, d * nz
    rx, ry, rz = px - ox, py - oy, pz - oz
    return rx * e1x + ry * e1y + rz * e1z, rx * e2x + ry * e2y + rz * e2z


@njit(cache=True, error_model="numpy")
def height(px: float, py: float, pz: float, nx: float, ny: float, nz: float, d: float) -> float:
    """Signed distance of p above plane (n, d) [m]: positive in free space."""
    return nx * px + ny * py + nz * pz - d


@njit(cache=True, error_model="numpy")
def ray_plane(
    ox: float, oy: float, oz: float, dx: float, dy: float, dz: float,
    nx: float, ny: float, nz: float, d: float,
) -> float:
    """Distance [m] along the unit ray o + t dir to plane (n, d); -1.0 when it misses.

    A ray misses when it runs parallel to the plane, away from it, or starts inside.
    """
    den = nx * dx + ny * dy + nz * dz
    if den > -1e-9:
        return -1.0
    h = nx * ox + ny * oy + nz * oz - d
    if h < 0.0:
        return -1.0
    return -h / den


@njit(cache=True, error_model="numpy")
def sym3_min_eigen(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float
                   ) -> tuple[float, float, float, float, float, float]:
    """Eigenvalues (ascending) of a symmetric 3x3 matrix and the unit eigenvector of the
    smallest one, in closed form (trigonometric solution of the characteristic cubic;
    the eigenvector is the largest cross product of two rows of ``A - w0 I``).

    Avoids a LAPACK call per fit inside compiled loops; tests check it against
    ``numpy.linalg.eigh``.
    """
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 <= 1e-300 * (abs(q) + 1e-300) or p1 == 0.0:
        # diagonal
        # (scalars only, no list: callable from loops compiled without the refcounted runtime)
        lo = min(a00, a11, a22)
        hi = max(a00, a11, a22)
        mid = max(min(a00, a11), min(max(a00, a11), a22))  # the median, exactly
        if a00 <= a11 and a00 <= a22:
            return lo, mid, hi, 1.0, 0.0, 0.0
        if a11 <= a22:
            return lo, mid, hi, 0.0, 1.0, 0.0
        return lo, mid, hi, 0.0, 0.0, 1.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p * p * p)
    r = min(1.0, max(-1.0, r))
    phi = math.acos(r) / 3.0
    w2 = q + 2.0 * p * math.cos(phi)
    w0 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    w1 = 3.0 * q - w0 - w2
    # eigenvector of w0: cross products of the rows of A - w0 I
    r0x, r0y, r0z = a00 - w0, a01, a02
    r1x, r1y, r1z = a01, a11 - w0, a12
    r2x, r2y, r2z = a02, a12, a22 - w0
    c0 = (r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x)
    c1 = (r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x)
    c2 = (r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x)
    n0 = c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]
    n1 = c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2]
    n2 = c2[0] * c2[0] + c2[1] * c2[1] + c2[2] * c2[2]
    c = c0
    nn = n0
    if n1 > nn:
        c = c1
        nn = n1
    if n2 > nn:
        c = c2
        nn = n2
    inv = 1.0 / math.sqrt(nn) if nn > 0.0 else 0.0
    if inv == 0.0:
        return w0, w1, w2, 0.0, 0.0, 1.0
    return w0, w1, w2, c[0] * inv, c[1] * inv, c[2] * inv


@njit(cache=True, error_model="numpy")
def fit_plane(points: np.ndarray, n_points: int, vx: float, vy: float, vz: float) -> tuple[float, float, float, float, float]:
    """Least-squares plane through the first ``n_points`` rows of ``points`` (N, 3) [m].

    Total least squares: the normal is the eigenvector of the scatter matrix with the
    smallest eigenvalue. Its sign is chosen so that the viewpoint ``v`` (the sensor) lies
    on the positive side (free space). Returns (nx, ny, nz, d, rms) with rms the RMS
    point-to-plane residual [m]; rms = -1 when fewer than 3 points or the points are
    (nearly) collinear, in which case the plane is undefined.
    """
    if n_points < 3:
        return 0.0, 0.0, 1.0, 0.0, -1.0
    cx = 0.0
    cy = 0.0
    cz = 0.0
    for i in range(n_points):
        cx += points[i, 0]
        cy += points[i, 1]
        cz += points[i, 2]
    cx /= n_points
    cy /= n_points
    cz /= n_points
    # scatter matrix in scalars: no allocation, so the fit runs inside loops compiled
    # without the reference-counted runtime (see sim.runner._loop)
    s00 = s01 = s02 = s11 = s12 = s22 = 0.0
    for i in range(n_points):
        a = points[i, 0] - cx
        b = points[i, 1] - cy
        c = points[i, 2] - cz
        s00 += a * a
        s01 += a * b
        s02 += a * c
        s11 += b * b
        s12 += b * c
        s22 += c * c
    w0, w1, w2, ex, ey, ez = sym3_min_eigen(s00, s01, s02, s11, s12, s22)
    # collinear points: two eigenvalues ~ 0, plane undefined
    if w1 <= 1e-12 * max(w2, 1e-300):
        return 0.0, 0.0, 1.0, 0.0, -1.0
    nx, ny, nz = normalize3(ex, ey, ez)
    d = nx * cx + ny * cy + nz * cz
    if nx * vx + ny * vy + nz * vz - d < 0.0:
        nx, ny, nz, d = -nx, -ny, -nz, -d
    rms = math.sqrt(max(w0, 0.0) / n_points)
    return nx, ny, nz, d, rms
