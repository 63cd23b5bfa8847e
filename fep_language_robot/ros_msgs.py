"""ROS message helpers shared by the nodes: JSON text, time fields, images, observations.

The plain functions need no ROS; ``subscribe_observations`` wires a node's camera and joint
subscriptions into an ``observations.ObservationBuffer``.
"""

import json

import numpy as np

# Seconds between two warnings about unusable camera frames or joint states.
WARN_EVERY_S = 5.0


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


def image_fields(rgb):
    """Return the fields of an rgb8 ``sensor_msgs/Image`` holding uint8 (H, W, 3) ``rgb``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'an image must be (H, W, 3), got {rgb.shape}')
    h, w, _ = rgb.shape
    return {'height': h, 'width': w, 'encoding': 'rgb8', 'is_bigendian': 0, 'step': 3 * w,
            'data': rgb.tobytes()}


def subscribe_observations(node, buffer, image_topic, joint_topic, image_size=None):
    """Feed ``buffer`` with ``node``'s camera frames and joint states, at their receive times.

    Both topics use sensor-data QoS; frames are resized to ``image_size`` (None: as they come).
    Unusable messages are dropped with a throttled warning.
    """
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, JointState

    from fep_language_robot.data import DatasetError, image_to_rgb

    def now_ns():
        return node.get_clock().now().nanoseconds

    def on_image(msg):
        try:
            buffer.add_frame(now_ns(), image_to_rgb(msg, image_size))
        except DatasetError as e:
            node.get_logger().warning(f'camera frame ignored: {e}',
                                      throttle_duration_sec=WARN_EVERY_S)

    def on_joints(msg):
        if not buffer.add_joint_state(now_ns(), msg.name, msg.position):
            node.get_logger().warning('joint state ignored: names and positions differ or a '
                                      'value is not finite', throttle_duration_sec=WARN_EVERY_S)

    node.create_subscription(Image, image_topic, on_image, qos_profile_sensor_data)
    node.create_subscription(JointState, joint_topic, on_joints, qos_profile_sensor_data)
