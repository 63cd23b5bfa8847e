"""recorder_node: record topics into a rosbag2 bag (MCAP, zstd chunks), as ``ros2 bag record``.

Subscribes raw (the exact CDR bytes, no deserialisation) to each topic once it has a publisher,
with the publishers' reliability and durability (so a best-effort camera and a latched topic are
both matched), and writes every message at its receive time (the middleware's arrival stamp,
``receive_ns``, so that a busy recorder does not shift it).  The publishers' offered QoS go
into the bag (``offered_qos_profiles`` in ``metadata.yaml``, as rosbag2 stores them), so that
``player_node`` offers them again.  Chunks are flushed every
``flush_s`` seconds, so a bag cut off by a crash is readable up to its last flushed chunk; on
Ctrl-C or SIGTERM the bag is closed properly (metadata.yaml written), with the messages that
had arrived but were still queued for the executor (``drain``).
"""

import importlib
import sys
import time
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)

from fep_language_robot.core.node_main import (Param, declare_params, receive_ns, run_node,
                                               topic_problem)
from fep_sim_bridge.bags import CHUNK_BYTES, TOPIC_TYPES, BagError, BagWriter, typestore

NAME = 'recorder_node'
DRAIN_S = 2.0   # at shutdown, at most this long to write the messages still queued
PARAMS = {
    'bag': Param('', 'output bag directory (must not exist); empty: '
                     'bags/rosbag2_YYYY_MM_DD-HH_MM_SS'),
    'topics': Param(list(TOPIC_TYPES), 'topics to record',
                    check=lambda ts: next(filter(None, map(topic_problem, ts)), None)),
    'flush_s': Param(0.5, 'seconds between flushes: at most this much is lost in a crash',
                     0.01, 3600.0),
    'chunk_bytes': Param(CHUNK_BYTES, 'MCAP chunk size (bytes) before compression', 1024,
                         1 << 30),
    'compress': Param(True, 'zstd-compress MCAP chunks'),
    'discovery_s': Param(0.1, 'seconds between looks for publishers of not yet recorded topics',
                         0.01, 60.0),
    'depth': Param(100, 'subscription queue depth', 1, 100000),
}


def default_bag_name(now=None):
    """Return ``bags/rosbag2_YYYY_MM_DD-HH_MM_SS``, the name ``ros2 bag record`` would pick."""
    return time.strftime('bags/rosbag2_%Y_%m_%d-%H_%M_%S', time.localtime(now))


def message_class(msgtype):
    """Return the rclpy message class of ``pkg/msg/Name``; ImportError/AttributeError if none."""
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def subscription_qos(publisher_qos, depth):
    """Return a QoS that matches every publisher: reliable, latched only if all of them are."""
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos)
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos)
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def bag_qos(profiles):
    """Turn rclpy ``QoSProfile``s (the publishers' offers) into rosbags ``Qos`` for the bag."""

    def policy(enum, value):
        try:
            return enum(int(value))
        except ValueError:
            return enum.UNKNOWN

    def duration(d):
        return QosTime(d.nanoseconds // 10**9, d.nanoseconds % 10**9)
    return [Qos(policy(QosHistory, q.history), int(q.depth),
                policy(QosReliability, q.reliability), policy(QosDurability, q.durability),
                duration(q.deadline), duration(q.lifespan), policy(QosLiveliness, q.liveliness),
                duration(q.liveliness_lease_duration), bool(q.avoid_ros_namespace_conventions))
            for q in profiles]


class RecorderNode(Node):
    """Record the topics as they appear into one bag (see the module doc)."""

    def __init__(self, **node_args):
        super().__init__(NAME, **node_args)
        p = declare_params(self, PARAMS)
        self.path = Path(p['bag'] or default_bag_name())
        self.depth = int(p['depth'])
        self.pending = list(dict.fromkeys(p['topics']))
        self.subs = {}
        self.writer = BagWriter(self.path, topics={}, compress=bool(p['compress']),
                                chunk_bytes=int(p['chunk_bytes']),
                                flush_s=float(p['flush_s']))
        self.create_timer(float(p['discovery_s']), self.discover)
        self.create_timer(float(p['flush_s']), self.writer.flush)
        self.get_logger().info(f'recording {", ".join(self.pending)} into {self.path}')
        self.discover()

    def discover(self):
        """Subscribe to each pending topic that now has publishers."""
        for topic in list(self.pending):
            if not self.context.ok():
                return    # shutting down: the graph can no longer be asked
            pubs = self.get_publishers_info_by_topic(topic)
            if not pubs:
                continue
            self.pending.remove(topic)
            msgtype = pubs[0].topic_type
            if msgtype not in typestore().types:
                self.get_logger().error(f'not recording {topic}: type {msgtype} is not a '
                                        'Jazzy message type known to rosbags')
                continue
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.get_logger().error(f'not recording {topic}: cannot import {msgtype}')
                continue
            offered = [x.qos_profile for x in pubs]
            qos = subscription_qos(offered, self.depth)
            self.writer.add_topic(topic, msgtype, qos=bag_qos(offered))
            self.subs[topic] = self.create_subscription(
                cls, topic, self.make_callback(topic, msgtype), qos, raw=True)
            self.get_logger().info(f'recording {topic} ({msgtype}, '
                                   f'{qos.reliability.name.lower()}, '
                                   f'{qos.durability.name.lower()})')

    def make_callback(self, topic, msgtype):
        def callback(data, info):
            self.writer.write_raw(topic, receive_ns(self, info), data, msgtype)
        return callback

    def drain(self, limit_s=DRAIN_S):
        """Write what the subscriptions hold but the executor has not handed over; return how many.

        At Ctrl-C the executor stops with the messages it has not run yet still queued (a
        recorder behind on a loaded machine: the last frames, an episode's end marker); taking
        them here loses nothing that had arrived.  At most ``limit_s`` seconds.
        """
        end, n = time.monotonic() + limit_s, 0
        for topic, sub in list(self.subs.items()):
            while time.monotonic() < end:
                try:
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, sub.raw)
                except Exception:  # the subscription is gone: nothing more to take
                    break
                if got is None:
                    break
                self.writer.write_raw(topic, receive_ns(self, got[1]), got[0])
                n += 1
        return n

    def close(self):
        """Finish the bag (called by run_node on shutdown), with what is still queued."""
        n = self.drain()
        self.writer.close()
        self.get_logger().info(f'{self.writer.count} messages in {self.path}'
                               + (f' ({n} taken from the queues at shutdown)' if n else ''))


def main(argv=None):
    """Run the recorder node."""
    return run_node(RecorderNode, NAME, __doc__, PARAMS, argv, fatal=(BagError,))


if __name__ == '__main__':
    sys.exit(main())
