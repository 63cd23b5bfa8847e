"""Live observations for the planner and describer nodes: camera frames and joint states.

``ObservationBuffer`` keeps the last ``max_messages`` camera frames and joint vectors, each with
its receive time (ns on the node's clock, the one clock both topics share, as bag time is for
the loader; ``core.node_main.receive_ns``: the middleware's arrival stamp, not the callback's
time).  The planner takes the latest of each (``latest`` / ``wait_latest``); the describer cuts
a window of the past into ``T`` frames with the loader's resampling rule (``data.resample``: T
evenly spaced instants from the window's start to its end, the nearest message in time among
those received inside the window, at least T of each).

Joint states are picked by name in ``JOINT_NAMES`` order; joints may come in separate messages
(each joint keeps its last value) and other joints are ignored.  A joint vector is stored once
every model joint has been heard of.  Plain Python (no ROS), thread-safe;
``subscribe_observations`` wires a node's camera and joint subscriptions into a buffer.
"""

import threading
import time
from collections import deque

import numpy as np
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState

from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.node_main import receive_ns
from fep_language_robot.data import DatasetError, image_to_rgb, resample

# Camera frames and joint states: best effort as sensor data, but a queue of 100 (5 s at 20 Hz)
# rather than sensor-data QoS's 5: rclpy's MultiThreadedExecutor (the planner's) falls behind by
# more than 5 messages now and then, and keep-last drops the rest (measured on a 2-core AMD EPYC
# with AVX2, a bag of 103 frames at 20 Hz: 23-40 arrived with 5, 103 with 100).
SENSOR_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.BEST_EFFORT)

# A window must hold a message this close (seconds) to each of its ends, so that a buffer that
# no longer reaches back to the window's start (or a topic that stopped) is not resampled into
# a sequence of repeated frames.
DEFAULT_MAX_EDGE_GAP_S = 0.25
# Seconds between two warnings about unusable camera frames or joint states.
WARN_EVERY_S = 5.0


class SilentTopicError(RuntimeError):
    """No message (or none recent enough) on a topic; ``topics`` names the silent ones."""

    def __init__(self, topics, since=''):
        self.topics = tuple(topics)
        super().__init__(f'no message on {" and ".join(self.topics)}{since}: is the '
                         f'{"publisher" if len(self.topics) == 1 else "simulator"} running?')


class WindowError(ValueError):
    """A window of the past that cannot become T frames; the message says why."""


class ObservationBuffer:
    """The last ``max_messages`` frames and joint vectors, with their receive times."""

    def __init__(self, max_messages=600, image_topic='/camera/image_raw',
                 joint_topic='/joint_states'):
        if int(max_messages) < 1:
            raise ValueError(f'max_messages must be at least 1, got {max_messages}')
        self.image_topic, self.joint_topic = image_topic, joint_topic
        self.frames = deque(maxlen=int(max_messages))   # (t_ns, uint8 (H, W, 3))
        self.joints = deque(maxlen=int(max_messages))   # (t_ns, float64 (J,))
        self._known = {}
        self._cond = threading.Condition()

    def add_frame(self, t_ns, rgb):
        """Store a camera frame (uint8 (H, W, 3) RGB) received at ``t_ns``."""
        rgb = np.asarray(rgb, dtype=np.uint8)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f'a frame must be (H, W, 3), got {rgb.shape}')
        with self._cond:
            self.frames.append((self._after(self.frames, t_ns), rgb))
            self._cond.notify_all()

    def add_joint_state(self, t_ns, names, positions):
        """Store a joint state by name; return False (and store nothing) if it is unusable.

        Unusable: names and positions of different lengths, or a non-finite model joint.
        """
        names, positions = list(names), list(positions)
        if len(names) != len(positions):
            return False
        update = {n: float(q) for n, q in zip(names, positions) if n in JOINT_NAMES}
        if not all(np.isfinite(q) for q in update.values()):
            return False
        with self._cond:
            self._known.update(update)
            if len(self._known) == len(JOINT_NAMES) and update:
                q = np.array([self._known[n] for n in JOINT_NAMES], dtype=np.float64)
                self.joints.append((self._after(self.joints, t_ns), q))
                self._cond.notify_all()
        return True

    @staticmethod
    def _after(buf, t_ns):
        """Return ``t_ns``, or the last time of ``buf`` if earlier (times never go back)."""
        return max(int(t_ns), buf[-1][0]) if buf else int(t_ns)

    def _silent(self, after_ns):
        silent = []
        for topic, buf in ((self.image_topic, self.frames), (self.joint_topic, self.joints)):
            if not buf or (after_ns is not None and buf[-1][0] < after_ns):
                silent.append(topic)
        return silent

    def latest(self, after_ns=None, since=''):
        """Return (frame, joints, t_frame_ns, t_joints_ns) of the newest messages.

        With ``after_ns``, both must have been received at or after it.  Raises
        ``SilentTopicError`` naming the topics without such a message (``since`` says, in its
        message, since when: e.g. " in the last 1.0 s").
        """
        with self._cond:
            silent = self._silent(after_ns)
            if silent:
                raise SilentTopicError(silent, since)
            (tf, frame), (tj, q) = self.frames[-1], self.joints[-1]
            return frame, q.copy(), tf, tj

    def wait_latest(self, after_ns=None, timeout_s=1.0, stop=None, since=''):
        """Like ``latest`` but wait up to ``timeout_s`` for the messages to arrive.

        ``stop`` (a ``threading.Event``) ends the wait early, raising ``SilentTopicError``.
        """
        end = time.monotonic() + timeout_s
        with self._cond:
            while self._silent(after_ns):
                left = end - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    break
                self._cond.wait(min(left, 0.1))
            return self.latest(after_ns, since)

    def window(self, t0_ns, t1_ns, T, max_edge_gap_s=DEFAULT_MAX_EDGE_GAP_S):
        """Resample the messages received in [t0_ns, t1_ns] to ``T`` frames and joint vectors.

        Return (frames uint8 (T, H, W, 3), joints float64 (T, J)).  Raises ``WindowError`` when
        the window is empty or reversed, a topic has fewer than ``T`` messages in it, or its
        first or last message is more than ``max_edge_gap_s`` from the window's ends.
        """
        if t1_ns <= t0_ns:
            raise WindowError(f'empty window: ends {(t0_ns - t1_ns) / 1e9:.3f} s before it '
                              'starts')
        with self._cond:
            frames, joints = list(self.frames), list(self.joints)
        picked = []
        gap_ns = int(max_edge_gap_s * 1e9)
        for topic, buf, what in ((self.image_topic, frames, 'camera frames'),
                                 (self.joint_topic, joints, 'joint states')):
            times = np.array([t for t, _ in buf], dtype=np.int64)
            w, idx = resample(times, t0_ns, t1_ns, T)
            n = w.stop - w.start
            span = f'{(t1_ns - t0_ns) / 1e9:.2f} s window'
            if n < T:
                raise WindowError(f'not enough data: the {span} holds {n} {what} from {topic}, '
                                  f'fewer than T={T}')
            first, last = times[w.start], times[w.stop - 1]
            if first - t0_ns > gap_ns or t1_ns - last > gap_ns:
                raise WindowError(
                    f'not enough data: {topic} covers only {(first - t0_ns) / 1e9:.2f} .. '
                    f'{(last - t0_ns) / 1e9:.2f} s of the {span} (the buffer holds the last '
                    f'{len(buf)} messages)')
            picked.append([buf[i][1] for i in idx])
        return np.stack(picked[0]), np.stack(picked[1])


def subscribe_observations(node, buffer, image_topic, joint_topic, image_size=None):
    """Feed ``buffer`` with ``node``'s camera frames and joint states, at their receive times.

    Both topics use ``SENSOR_QOS`` (best effort); frames are resized to ``image_size`` (None:
    as they come).
    Unusable messages are dropped with a throttled warning.
    """
    def on_image(msg, info):
        try:
            buffer.add_frame(receive_ns(node, info), image_to_rgb(msg, image_size))
        except DatasetError as e:
            node.get_logger().warning(f'camera frame ignored: {e}',
                                      throttle_duration_sec=WARN_EVERY_S)

    def on_joints(msg, info):
        if not buffer.add_joint_state(receive_ns(node, info), msg.name, msg.position):
            node.get_logger().warning('joint state ignored: names and positions differ or a '
                                      'value is not finite', throttle_duration_sec=WARN_EVERY_S)

    node.create_subscription(Image, image_topic, on_image, SENSOR_QOS)
    node.create_subscription(JointState, joint_topic, on_joints, SENSOR_QOS)
