"""player_node: replay a rosbag2 bag onto its topics, as ``ros2 bag play``.

Messages are published unchanged (their recorded CDR bytes, so header stamps are the recorded
ones), spaced as recorded divided by ``rate`` (2.0 plays twice as fast).  Every topic is
published reliable (which reliable and best-effort subscribers both accept) and with the
durability recorded in the bag (``offered_qos_profiles``): transient local where every recorded
publisher offered it (``/sim/scene``), with the recorded depth, so that late and latched
subscribers get the last message; bags without recorded QoS get this project's (``TOPIC_QOS``).

Start: the player waits (up to ``wait_s`` seconds of wall time) until every topic it plays has
a matched subscriber, then ``delay_s`` more, and only then starts the bag's clock: so no
subscriber that was started with it misses the first messages, whatever the ``rate``.  Topics
still without a subscriber after ``wait_s`` are named in the log.  With ``publish_clock`` the
recorded time goes out on ``/clock`` for nodes that run with ``use_sim_time``.  Damaged or cut-off
bags play every intact chunk.  The node exits when the bag has been played (unless ``loop``).
"""

import sys
import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import QosDurability
from rosgraph_msgs.msg import Clock

from fep_language_robot.core.node_main import Param, ParamError, declare_params, run_node
from fep_sim_bridge.bags import TOPIC_QOS, BagError, bag_summary, offered_qos, read_raw
from fep_sim_bridge.recorder_node import message_class

NAME = 'player_node'
ACK_TIMEOUT_S = 5.0  # at the end of a bag, how long to wait for subscribers to acknowledge
PARAMS = {
    'bag': Param('', 'bag directory (or .mcap file) to play'),
    'rate': Param(1.0, 'playback speed: 1.0 as recorded, 2.0 twice as fast', 0.01, 1000.0),
    'topics': Param([''], 'topics to play; [""] plays all'),
    'wait_s': Param(10.0, 'seconds (wall time) to wait at most for a subscriber on every '
                          'played topic before playing', 0.0, 3600.0),
    'delay_s': Param(0.2, 'seconds (wall time) to wait after that, before the first message',
                     0.0, 3600.0),
    'loop': Param(False, 'play the bag again and again'),
    'publish_clock': Param(False, 'publish the recorded time on /clock'),
    'depth': Param(100, 'publisher queue depth', 1, 100000),
}


def replay_qos(topic, profiles, depth):
    """Return the rclpy QoSProfile to offer ``topic`` with: reliable, recorded durability.

    ``profiles``: the recorded offers (rosbags ``Qos``); none: this project's ``TOPIC_QOS``.
    Transient local (with the recorded depth) only if every recorded publisher offered it.
    """
    if profiles:
        latched = all(p.durability == QosDurability.TRANSIENT_LOCAL for p in profiles)
        kept = max(int(p.depth) for p in profiles) or 1
    else:
        latched, kept = TOPIC_QOS.get(topic, (True, False, depth))[1:]
    return QoSProfile(depth=kept if latched else depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


class Playback:
    """Send a bag's messages to ``publish(topic, data, t_ns)`` at ``rate`` times recorded speed.

    Plain Python (no ROS), so that the timing is tested on its own; ``stop`` ends it early.
    """

    def __init__(self, path, publish, rate=1.0, topics=None, clock=time.monotonic):
        if not rate > 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        self.path, self.publish, self.rate, self.topics = path, publish, float(rate), topics
        self.clock = clock
        self.stopped = threading.Event()
        self.count = 0

    def play(self):
        """Play the bag once; return the number of messages sent."""
        wall0 = t0 = None
        for m in read_raw(self.path, self.topics):
            if self.stopped.is_set():
                break
            if t0 is None:
                wall0, t0 = self.clock(), m.t_ns
            wait = wall0 + (m.t_ns - t0) / 1e9 / self.rate - self.clock()
            if wait > 0:
                self.stopped.wait(wait)
            self.publish(m.topic, m.data, m.t_ns)
            self.count += 1
        return self.count

    def stop(self):
        """Stop playing as soon as possible."""
        self.stopped.set()


class PlayerNode(Node):
    """Play a bag on its topics at its recorded pace (see the module doc)."""

    def __init__(self):
        super().__init__(NAME)
        p = declare_params(self, PARAMS)
        if not p['bag']:
            raise ParamError('parameter bag: set the bag to play (-p bag:=PATH)')
        self.bag, self.loop = p['bag'], bool(p['loop'])
        topics = [t for t in p['topics'] if t] or None
        summary = bag_summary(self.bag)
        if summary['report']['damaged']:
            self.get_logger().warn(f'{self.bag} is damaged, playing what is intact: '
                                   f'{summary["error"]}')
        recorded = offered_qos(self.bag)
        self.pubs = {}
        for topic, info in summary['topics'].items():
            if topics is None or topic in topics:
                qos = replay_qos(topic, recorded.get(topic), int(p['depth']))
                self.pubs[topic] = self.create_publisher(message_class(info['type']),
                                                         topic, qos)
        self.clock_pub = None
        if p['publish_clock']:
            self.clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.playback = Playback(self.bag, self.send, p['rate'], list(self.pubs))
        self.get_logger().info(f'playing {self.bag} ({", ".join(self.pubs)}) at '
                               f'{p["rate"]}x once every topic has a subscriber (at most '
                               f'{p["wait_s"]} s) and {p["delay_s"]} s more')
        self.thread = threading.Thread(target=self.run,
                                       args=(float(p['wait_s']), float(p['delay_s'])),
                                       daemon=True)
        self.thread.start()

    def send(self, topic, data, t_ns):
        if self.clock_pub is not None:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = t_ns // 10**9, t_ns % 10**9
            self.clock_pub.publish(msg)
        self.pubs[topic].publish(data)

    def unmatched(self):
        return [t for t, pub in self.pubs.items() if pub.get_subscription_count() == 0]

    def run(self, wait, delay):
        end = time.monotonic() + wait
        while self.unmatched() and time.monotonic() < end:
            if self.playback.stopped.wait(0.02):
                return
        if self.unmatched():
            self.get_logger().warn(f'no subscriber after {wait} s on '
                                   f'{", ".join(self.unmatched())}; playing anyway')
        if self.playback.stopped.wait(delay):
            return
        while True:
            self.playback.play()
            if not self.loop or self.playback.stopped.is_set():
                break
        self.get_logger().info(f'played {self.playback.count} messages')
        if not self.playback.stopped.is_set():
            self.wait_acked(ACK_TIMEOUT_S)
            rclpy.try_shutdown(context=self.context)

    def wait_acked(self, timeout):
        """Wait until the subscribers have acknowledged every message sent (reliable topics).

        Shutting down right after the last publish can drop what is still in flight (seen
        under load: the end marker of an episode, the last message of a bag).
        """
        end = time.monotonic() + timeout
        pubs = dict(self.pubs, **({'/clock': self.clock_pub} if self.clock_pub else {}))
        for topic, pub in pubs.items():
            left = max(0.0, end - time.monotonic())
            if not pub.wait_for_all_acked(Duration(seconds=left)):
                self.get_logger().warn(f'{topic}: not every message was acknowledged within '
                                       f'{timeout} s')

    def close(self):
        self.playback.stop()
        self.thread.join(timeout=2.0)


def main(argv=None):
    """Run the player node."""
    return run_node(PlayerNode, NAME, __doc__, PARAMS, argv, fatal=(BagError,))


if __name__ == '__main__':
    sys.exit(main())
