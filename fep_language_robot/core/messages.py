"""The ROS messages the nodes build: status JSON, time fields, rgb8 images, joint trajectories.

One builder per message kind, shared by every node that publishes it (``rgb8_image`` by the
simulator and the planner, ``joint_trajectory`` by the planner and the demonstrator).
"""

import json

import numpy as np
from builtin_interfaces.msg import Duration, Time
from sensor_msgs.msg import Image
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint


def status_json(d):
    """Serialise a status dict to the text of a ``std_msgs/String``."""
    return json.dumps(d, sort_keys=True, allow_nan=False)


def finite(x):
    """Return a float, or None for NaN and infinities (JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def time_fields(ns):
    """Split nanoseconds into (sec, nanosec), as a ``builtin_interfaces`` Time or Duration."""
    ns = int(ns)
    return ns // 1_000_000_000, ns % 1_000_000_000


def seconds_ns(seconds):
    """Return seconds as integer nanoseconds."""
    return int(round(float(seconds) * 1e9))


def time_ns(t):
    """Return the nanoseconds of a ``builtin_interfaces`` Time or Duration."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def stamp(ns):
    """Return a ``builtin_interfaces/Time`` of ``ns`` nanoseconds."""
    sec, nanosec = time_fields(ns)
    return Time(sec=sec, nanosec=nanosec)


def rgb8_image(rgb, stamp_ns, frame_id=''):
    """Return an rgb8 ``sensor_msgs/Image`` of uint8 (H, W, 3) ``rgb`` stamped ``stamp_ns``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'an image must be (H, W, 3), got {rgb.shape}')
    h, w, _ = rgb.shape
    msg = Image(height=h, width=w, encoding='rgb8', is_bigendian=0, step=3 * w,
                data=rgb.tobytes())
    msg.header.stamp, msg.header.frame_id = stamp(stamp_ns), frame_id
    return msg


def joint_trajectory(joint_names, times, positions, start_ns):
    """Return a ``trajectory_msgs/JointTrajectory`` starting at ``start_ns``.

    Point k has ``positions[k]`` at ``time_from_start`` = ``times[k]`` seconds.
    """
    msg = JointTrajectory(joint_names=list(joint_names))
    msg.header.stamp = stamp(start_ns)
    for t, q in zip(times, positions):
        sec, nanosec = time_fields(seconds_ns(t))
        msg.points.append(JointTrajectoryPoint(positions=[float(x) for x in q],
                                               time_from_start=Duration(sec=sec,
                                                                        nanosec=nanosec)))
    return msg
