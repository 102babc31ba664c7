"""The KUKA LWR 4 arm of the MuJoCo scene: kinematics, limits, masses (SI, radians).

Sources:

* Kinematics: standard Denavit-Hartenberg parameters of the LWR 4 / 4+ (all ``a_i = 0``;
  ``d = 0.31, 0, 0.4, 0, 0.39, 0, 0.078`` m; ``alpha = +-90 deg`` alternating), as
  published for the arm by Jubien, Gautier and Janot, "Dynamic identification of the Kuka
  LightWeight robot: comparison between actual and confidential Kuka's parameters"
  (IEEE/ASME AIM 2014), and used by the KUKA LWR community models (e.g. the lwr_description
  package of Centro E. Piaggio, whose joint axes z, -y, z, +y, z, -y, z the table below
  gives in the zero configuration). ``d1 = 0.31`` is the height of the shoulder (joint 2)
  above the base plate (0.3105 m in some sources), 0.4 m and 0.39 m the upper arm and
  forearm, 0.078 m the wrist centre to the flange.
* Joint limits +-170 deg (joints 1, 3, 5, 7) and +-120 deg (2, 4, 6); maximum torques
  176, 176, 100, 100, 100, 38, 38 N m; maximum joint speeds 110, 110, 128, 128, 204,
  184, 184 deg/s: the LWR 4+ specification (KUKA Roboter GmbH, "Lightweight Robot 4+
  Specification", 2010; the same values in the lwr_description model).
* Link masses: KUKA does not publish them (the identified parameters are confidential,
  Jubien et al. 2014). Engineering values: five 1.7-2.7 kg segments, a 1.6 kg wrist and a
  0.3 kg flange, with the 2 kg base the datasheet's 16 kg; inertias are those of the
  capsules MuJoCo computes from the link geometry. Rotor inertia reflected through the
  gears (``armature``): 0.05 kg m^2 per joint, an engineering value.

The MJCF (``assets/lwr_liver.xml``) has every link frame aligned with the world in the
zero configuration; :func:`dh_forward` is the textbook chain of this table, and the tests
check that MuJoCo's flange pose equals it for random configurations.
"""

from __future__ import annotations

import math

import numpy as np

N_JOINTS = 7
DH_D_M = (0.31, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078)
DH_A_M = (0.0,) * 7
DH_ALPHA_RAD = (math.pi / 2, -math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, 0.0)
JOINT_LIMIT_RAD = tuple(math.radians(a) for a in (170, 120, 170, 120, 170, 120, 170))
TORQUE_LIMIT_NM = (176.0, 176.0, 100.0, 100.0, 100.0, 38.0, 38.0)
SPEED_LIMIT_RAD_S = tuple(math.radians(a) for a in (110, 110, 128, 128, 204, 184, 184))
BASE_TO_J1_M = 0.11  # the MJCF's joint 1 sits 0.11 m above the base plate (its position along z is free)


def dh_transform(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha), 4x4."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_forward(q) -> np.ndarray:
    """Flange pose (4x4) in the base frame for joint angles ``q`` [rad] (the DH chain above)."""
    t = np.eye(4)
    for i in range(N_JOINTS):
        t = t @ dh_transform(DH_A_M[i], DH_ALPHA_RAD[i], DH_D_M[i], float(q[i]))
    return t
