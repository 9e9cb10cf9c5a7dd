"""REP-103 orientations to alvimg compass headings, in one place.

ROS (REP-103) uses a body frame with x forward, y left, z up (FLU) and a world frame with x east,
y north, z up (ENU); a yaw is measured counter-clockwise from east. alvimg's heading is a compass
bearing, clockwise from north (``docs/CONVENTIONS.md``). The two are related by

    heading = pi/2 - yaw          (degrees: heading = 90 - yaw)

so yaw 0 (facing east) is heading 90, yaw 90 (north) is heading 0, yaw 180 (west) is heading 270
and yaw -90 (south) is heading 180. Positions need no conversion: ENU x, y are alvimg's x, y.

All functions take and return radians and broadcast over array arguments.
"""

from __future__ import annotations

import numpy as np

from alvimg.conventions import compass_from_xy, wrap_2pi, wrap_pi
from alvimg.errors import AlvimgError

MAGNETOMETER_FRAMES = ("flu", "frd")
FORWARD_AXES = ("x", "z")  # body axis facing forward: REP-103 body, camera optical frame


def yaw_from_quaternion(qx, qy, qz, qw):
    """Yaw (rotation about +z, counter-clockwise, radians in (-pi, pi]) of unit quaternions.

    The quaternion rotates body-frame vectors into the world frame (ROS ``orientation``);
    ``yaw = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))`` is the z-y-x Euler yaw, which for a tilted
    body is the direction of its forward axis projected on the floor.
    """
    qx, qy, qz, qw = (np.asarray(q, dtype=float) for q in (qx, qy, qz, qw))
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def compass_from_enu_yaw(yaw_rad):
    """Compass heading in [0, 2 pi) (clockwise from north) of an ENU yaw (CCW from east)."""
    return wrap_2pi(np.pi / 2.0 - np.asarray(yaw_rad, dtype=float))


def enu_yaw_from_compass(heading_rad):
    """The inverse of :func:`compass_from_enu_yaw`: ENU yaw in [-pi, pi)."""
    return wrap_pi(np.pi / 2.0 - np.asarray(heading_rad, dtype=float))


def compass_from_quaternion(qx, qy, qz, qw, forward_axis: str = "x"):
    """Compass heading in [0, 2 pi) of an orientation in a z-up (ENU) world.

    ``forward_axis`` is the body axis that points forward: ``"x"`` for REP-103 bodies (FLU),
    where this is ``90 deg - yaw``; ``"z"`` for camera optical frames (x right, y down,
    z forward), where it is the compass bearing of the optical axis projected on the floor.
    """
    if forward_axis == "x":
        return compass_from_enu_yaw(yaw_from_quaternion(qx, qy, qz, qw))
    if forward_axis != "z":
        raise AlvimgError(f"forward_axis={forward_axis!r} is not one of {FORWARD_AXES}")
    qx, qy, qz, qw = (np.asarray(q, dtype=float) for q in (qx, qy, qz, qw))
    # Third column of the rotation matrix: the body z axis in world coordinates.
    east = 2.0 * (qx * qz + qw * qy)
    north = 2.0 * (qy * qz - qw * qx)
    return compass_from_xy(east, north)


def compass_from_magnetic(mx, my, frame: str = "flu", declination_rad: float = 0.0):
    """Compass heading in [0, 2 pi) from a level magnetometer's horizontal field components.

    Parameters
    ----------
    mx, my : array_like
        Field along the sensor's x (forward) and y axes, any unit.
    frame : {"flu", "frd"}
        ``"flu"`` (REP-103: y left) or ``"frd"`` (aerospace/NED sensors: y right).
    declination_rad : float
        Magnetic declination (east positive), added to turn magnetic into true north.

    Notes
    -----
    In a FLU frame the horizontal field points to magnetic north, which for a robot with
    heading ``theta`` lies at ``-theta`` from forward, i.e. ``(cos theta, sin theta)`` in (x, y):
    hence ``theta = atan2(my, mx)``. No tilt compensation: the sensor is assumed level.
    """
    if frame not in MAGNETOMETER_FRAMES:
        raise AlvimgError(f"magnetometer frame {frame!r} is not one of {MAGNETOMETER_FRAMES}")
    my = np.asarray(my, dtype=float)
    if frame == "frd":
        my = -my
    return wrap_2pi(np.arctan2(my, np.asarray(mx, dtype=float)) + declination_rad)


def quaternion_from_compass(heading_rad) -> np.ndarray:
    """Level REP-103 orientation quaternions ``(..., 4)`` as (x, y, z, w) for compass headings.

    Used to write logs with known headings (tests, benchmarks).
    """
    half = 0.5 * enu_yaw_from_compass(heading_rad)
    zero = np.zeros_like(half)
    return np.stack([zero, zero, np.sin(half), np.cos(half)], axis=-1)
