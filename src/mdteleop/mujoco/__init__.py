"""The remote side in MuJoCo (optional: ``pip install -e '.[mujoco]'``).

A 7-DoF arm with the KUKA LWR 4's kinematics, joint and torque limits (``lwr``), a wrist
force/torque sensor, four distance sensors on the tool, a table and a soft object (a
tiltable plane or the liver with its stiffness areas) (``scene``, MJCF in ``assets``);
operational-space control of the TOP station's force (``control``); the world with the
built-in world's interface (``world``); the ``top --robot mujoco`` back-end (``robot``);
rendered, JPEG-encoded camera frames from the TOP's camera worker process (``camera``).

Nothing here is imported unless selected (``simulate --world mujoco``, ``top --robot
mujoco``, ``top --camera mujoco``): :func:`require` imports MuJoCo, or raises
:class:`~mdteleop.rt.devices.BackendUnavailable` with one line saying what to install.
"""

from __future__ import annotations

import os

INSTALL_HINT = "pip install -e '.[mujoco]' (or pip install 'mujoco>=4.1,<5')"
GL_HINT = ("headless rendering needs an OpenGL back-end: MUJOCO_GL=egl with libEGL and Mesa "
           "(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri), or MUJOCO_GL=osmesa with libosmesa6")


def require():
    """The ``mujoco`` module; ``BackendUnavailable`` (one line) when it is not installed."""
    from mdteleop.rt.devices import BackendUnavailable

    try:
        import mujoco
    except ImportError as e:
        raise BackendUnavailable(f"MuJoCo is not installed ({e}): {INSTALL_HINT}") from None
    return mujoco


def default_gl() -> str:
    """The OpenGL back-end for off-screen rendering: ``MUJOCO_GL`` if set, else ``egl``."""
    return os.environ.get("MUJOCO_GL") or "egl"
