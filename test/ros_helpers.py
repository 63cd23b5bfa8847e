"""What the tests that run ROS 2 nodes share: node processes, a private domain, a probe node.

Nodes under test run as ``python -m module`` processes with ``cwd`` = the repository root, so
that they use the source tree; the test's own node lives in a private ``rclpy.Context``.
"""

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def own_domain():
    """Return a ROS domain id of this test process's own (100..199).

    Suites running at the same time differ by pid; the workers of one ``pytest -n N`` run
    (pytest-xdist) take N consecutive ids of a block chosen by the run, so they never share one.
    """
    worker = os.environ.get('PYTEST_XDIST_WORKER', '')
    if not worker.startswith('gw'):
        return 100 + os.getpid() % 100
    n = max(1, min(100, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1'))))
    run = int(os.environ.get('PYTEST_XDIST_TESTRUNUID', '0')[:8] or '0', 16)
    return 100 + (run % (100 // n)) * n + int(worker[2:]) % n


# A domain of our own, so that tests running at the same time do not hear each other.
DOMAIN = own_domain()


def start_node(module, *params):
    """Start ``python -m module`` with ``-p`` parameters in the private domain."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    args = [sys.executable, '-m', module, '--ros-args']
    for p in params:
        args += ['-p', p]
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=_die_with_parent)


_prctl = ctypes.CDLL(None).prctl     # bound here: the forked child may not import (locks)


def _die_with_parent():
    """Have the kernel end a node when the test process ends (a timed-out test included)."""
    _prctl(1, signal.SIGTERM)      # PR_SET_PDEATHSIG


def stop(proc, sig=signal.SIGINT, timeout=10):
    """Send ``sig`` and wait; kill if it does not end.  Return its output."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.stdout.read()


class Probe:
    """A test node in a private context, spun by the test's thread; ``close()`` when done.

    ``listen`` collects (receive time in ns of the node's clock, message) in ``got[topic]``: the
    middleware's arrival stamp, as the nodes use (``core.node_main.receive_ns``).
    """

    def __init__(self, name='probe'):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.got = {}

    def now_ns(self):
        return self.node.get_clock().now().nanoseconds

    def listen(self, msg_type, topic, qos=10):
        from fep_language_robot.core.node_main import receive_ns
        self.got[topic] = []
        self.node.create_subscription(
            msg_type, topic, lambda m, info: self.got[topic].append((receive_ns(self.node, info),
                                                                     m)), qos)

    def spin(self, seconds, until=None):
        """Spin for ``seconds``, or until ``until()``; return whether ``until()`` came true."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)
            if until is not None and until():
                return True
        return until is None

    def spin_until(self, cond, timeout, what, procs=()):
        """Spin until ``cond()``; fail the test after ``timeout`` s or if a process died."""
        end = time.monotonic() + timeout
        while not cond():
            for p in procs:
                assert p.poll() is None, f'a node died while waiting for {what}:\n' + stop(p)
            assert time.monotonic() < end, f'timed out waiting for {what}'
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
