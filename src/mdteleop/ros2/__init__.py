"""ROS 2 interoperability (optional extra ``ros2``): a ROS 2 robot back-end for the TOP over DDS,
a ROS 2 fake robot (``mdteleop ros2-sim``) and the export of logs as ROS 2 bags.

No ROS installation is needed: messages are defined as DDS types with ROS 2 naming
(:mod:`mdteleop.ros2.msgs`: ``rt/`` topic prefixes, ``pkg::msg::dds_::Type_`` type names,
CDR encoding) and carried by Eclipse Cyclone DDS (``cyclonedds``), the default middleware
of several ROS 2 distributions. Guide: ``docs/ros2.md``.

Nothing here imports ``cyclonedds`` or ``rosbags`` at package import; :func:`require` says
what to install when they are missing.
"""

from __future__ import annotations

import importlib

EXTRA_HINT = "pip install 'mdteleop[ros2]'"


def require(module: str = "cyclonedds", what: str = "the ROS 2 back-end") -> None:
    """Import ``module`` or raise :class:`~mdteleop.rt.devices.BackendUnavailable` with one line
    saying what to install."""
    from mdteleop.rt.devices import BackendUnavailable

    try:
        importlib.import_module(module)
    except ImportError as e:
        raise BackendUnavailable(f"{what} needs the Python package {module!r} ({EXTRA_HINT}): {e}") from None
