"""describer_node: say which sentence describes the behaviour the robot just showed.

Buffers the last ``buffer_messages`` messages of ``/camera/image_raw`` (best effort) and
``/joint_states``, each at its receive time, and describes a window of them with the language
inference (``fep_language_robot.inference.Describer``) whenever

- ``episode``: an end marker arrives on ``/task/episode`` (``std_msgs/String`` JSON); window =
  from that episode's start marker to its end marker (receive times);
- ``trajectory``: a trajectory arrives on ``/arm_controller/joint_trajectory``; window = from its
  receive time to that plus its last ``time_from_start``, described ``settle_s`` after that
  window has passed.  A trajectory replaced by a newer one before it ended is not described
  (an ``error`` status says so), as the arm never finished it;
- ``request``: a ``std_msgs/Empty`` on ``/describer/request``; window = the last (T - 1) * dt
  seconds (4.9 s for T = 50 at 10 Hz) before the request.

Receive times are the middleware's arrival stamps (``core.node_main.receive_ns``); a window is
cut once both topics have a message from after its end (at most ``max_edge_gap_s`` later), so
that messages still waiting for the executor are in it.  The window becomes T frames with the
loader's rule (``fep_language_robot.observations``).  The
sentence goes out on ``/describer/sentence`` (``std_msgs/String``), the details on
``/describer/status`` (JSON: state ``done`` with sentence, words, confidence, word_probs,
trigger, window, seconds, loss and, for ``method`` compare, the ranking of the best candidate
sentences [sentence, free energy, probability]; or state ``error`` with the reason, e.g. not
enough data in the window).  Descriptions run one at a time on a worker thread; at most
``queue_size`` wait, more are rejected with an ``error`` status.  No callback blocks, so the
node spins on a single-threaded executor (rclpy's multi-threaded one falls behind a 20 Hz camera
on a slow CPU).  A bad checkpoint stops the
node at start-up (exit 1).
"""

import sys
import threading
from dataclasses import dataclass, field

import numpy as np
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Empty, String
from trajectory_msgs.msg import JointTrajectory

from fep_language_robot.checkpoint import CheckpointError
from fep_language_robot.core.episode import parse_marker
from fep_language_robot.core.messages import finite, status_json
from fep_language_robot.core.node_main import (Param, declare_params, device_problem,
                                               receive_ns, run_node, topic_problem)
from fep_language_robot.inference import Describer
from fep_language_robot.observations import (DEFAULT_MAX_EDGE_GAP_S, ObservationBuffer,
                                             SilentTopicError, WindowError,
                                             subscribe_observations)
from fep_language_robot.worker import WorkerThread

NAME = 'describer_node'
TRIGGERS = ('episode', 'trajectory', 'request')
PARAMS = {
    'checkpoint': Param('', 'model checkpoint (.pt); empty: the one shipped with the package'),
    'method': Param('compare', 'compare: the sentence whose plan from the first frame '
                               'explains the window best; pb: the paper\'s PB fit (eq. 30)',
                    choices=('compare', 'pb')),
    'iterations': Param(50, 'inference iterations per description (method pb)', 1, 100000),
    'samples': Param(5, 'stochastic samples per iteration (one batch; method pb)', 1, 10000),
    'device': Param('auto', 'torch device: auto, cpu, cuda, cuda:N', check=device_problem),
    'seed': Param(0, 'random seed of the describer (the same seed gives the same result)', 0,
                  2**31 - 1),
    'triggers': Param(list(TRIGGERS), 'what starts a description: episode, trajectory, '
                                      'request', choices=TRIGGERS),
    'buffer_messages': Param(600, 'camera frames and joint states kept (600: 30 s at 20 Hz)',
                             2, 10**7),
    'queue_size': Param(4, 'descriptions that may wait while one runs; more are rejected', 1,
                        10000),
    'settle_s': Param(0.3, 'seconds after a trajectory\'s end before it is described', 0.0,
                      60.0),
    'max_edge_gap_s': Param(DEFAULT_MAX_EDGE_GAP_S, 'a window needs messages this close '
                                                    '(seconds) to its start and end', 0.001,
                            60.0),
    'image_topic': Param('/camera/image_raw', 'camera (sensor_msgs/Image)', check=topic_problem),
    'joint_topic': Param('/joint_states', 'joint states (sensor_msgs/JointState)',
                         check=topic_problem),
    'episode_topic': Param('/task/episode', 'episode markers (std_msgs/String JSON)',
                           check=topic_problem),
    'command_topic': Param('/arm_controller/joint_trajectory', 'trajectories sent to the arm',
                           check=topic_problem),
    'request_topic': Param('/describer/request', 'describe the last (T - 1) * dt seconds '
                                                 '(std_msgs/Empty)', check=topic_problem),
    'sentence_topic': Param('/describer/sentence', 'described sentences (std_msgs/String)',
                            check=topic_problem),
    'status_topic': Param('/describer/status', 'JSON details of every description',
                          check=topic_problem),
}
STATUS_DEPTH = 100
POLL_S = 0.05


@dataclass
class Job:
    """A window of the past to describe: trigger, window (ns) and when it can be described."""

    job_id: int
    trigger: str
    t0_ns: int
    t1_ns: int
    due_ns: int
    info: dict = field(default_factory=dict)

    def window(self):
        """Return the window as JSON-able data."""
        return {'start_ns': int(self.t0_ns), 'end_ns': int(self.t1_ns),
                'seconds': round((self.t1_ns - self.t0_ns) / 1e9, 4)}


class JobQueue:
    """Description jobs, the earliest due first, at most ``size`` waiting."""

    def __init__(self, size):
        self.size = int(size)
        self.jobs = []
        self._cond = threading.Condition()

    def put(self, job):
        """Queue ``job``; raise ``OverflowError`` when ``size`` jobs already wait."""
        with self._cond:
            if len(self.jobs) >= max(self.size, 1):
                raise OverflowError(f'{len(self.jobs)} descriptions already wait '
                                    f'(queue_size {self.size})')
            self.jobs.append(job)
            self.jobs.sort(key=lambda j: (j.due_ns, j.job_id))
            self._cond.notify_all()

    def remove(self, trigger, t_ns):
        """Remove and return the waiting jobs of ``trigger`` whose window ends after ``t_ns``."""
        with self._cond:
            gone = [j for j in self.jobs if j.trigger == trigger and j.t1_ns > t_ns]
            self.jobs = [j for j in self.jobs if j not in gone]
            return gone

    def take_due(self, now_ns, timeout_s):
        """Return the first job due by ``now_ns`` (removed from the queue), or None."""
        with self._cond:
            if not self.jobs or self.jobs[0].due_ns > now_ns:
                self._cond.wait(timeout_s)
            if self.jobs and self.jobs[0].due_ns <= now_ns:
                return self.jobs.pop(0)
            return None

    def __len__(self):
        with self._cond:
            return len(self.jobs)


class Triggers:
    """Turn episode markers, executed trajectories and requests into ``Job``s.

    ``T`` frames at ``dt`` seconds set the request window; ``settle_s`` delays trajectories.
    """

    def __init__(self, T, dt, settle_s=0.3, enabled=TRIGGERS):
        unknown = [t for t in enabled if t not in TRIGGERS]
        if unknown:
            raise ValueError(f'unknown trigger(s) {unknown}, expected some of {list(TRIGGERS)}')
        self.T, self.dt, self.settle_ns = int(T), float(dt), int(settle_s * 1e9)
        self.enabled = set(enabled)
        self.count = 0
        self.episode_start = None      # (t_ns, marker)

    def _job(self, trigger, t0, t1, due, **info):
        self.count += 1
        return Job(self.count, trigger, int(t0), int(t1), int(due), info)

    def on_marker(self, t_ns, text):
        """Handle an episode marker; return the Job of an episode that ended, else None."""
        if 'episode' not in self.enabled:
            return None
        marker = parse_marker(text)
        if marker is None:
            return None
        if marker['phase'] == 'start':
            self.episode_start = (t_ns, marker)
            return None
        if self.episode_start is None:
            return self._job('episode', t_ns, t_ns, t_ns, reference=marker.get('sentence'),
                             error='an end marker without a start marker: the episode\'s '
                                   'start was missed (the node started during the episode?)')
        t0, start = self.episode_start
        self.episode_start = None
        return self._job('episode', t0, t_ns, t_ns, reference=start.get('sentence'),
                         seed=start.get('seed'), success=marker.get('success'))

    def on_trajectory(self, t_ns, duration_s):
        """Return the Job of a trajectory received at ``t_ns`` lasting ``duration_s``."""
        if 'trajectory' not in self.enabled:
            return None
        t1 = t_ns + int(round(duration_s * 1e9))
        return self._job('trajectory', t_ns, t1, t1 + self.settle_ns)

    def on_request(self, t_ns):
        """Return the Job of a request at ``t_ns``: the last (T - 1) * dt seconds."""
        if 'request' not in self.enabled:
            return None
        return self._job('request', t_ns - int(round((self.T - 1) * self.dt * 1e9)), t_ns,
                         t_ns)


def description_status(job, d):
    """Return the ``/describer/status`` dict of a Description ``d`` of ``job``."""
    out = {'state': 'done' if d.sentence is not None else 'error', 'job_id': job.job_id,
           'trigger': job.trigger, 'window': job.window(), 'sentence': d.sentence,
           'words': list(d.words), 'confidence': finite(d.confidence),
           'word_probs': [finite(p) for p in np.asarray(d.word_probs).ravel()],
           'loss': finite(d.loss), 'seconds': round(float(d.seconds), 4),
           'ranking': [[r[0], finite(r[1]), finite(r[2])] for r in d.ranking]}
    out.update(job.info)
    if d.sentence is None:
        out['reason'] = f'the decoded words {" ".join(d.words)} are not a sentence'
    return out


def error_status(job, reason):
    """Return an ``error`` status of ``job``."""
    out = {'state': 'error', 'job_id': job.job_id, 'trigger': job.trigger,
           'window': job.window(), 'reason': reason}
    out.update(job.info)
    return out


class DescribeWorker(WorkerThread):
    """Describe due jobs one at a time on a thread of its own.

    ``describer``: an ``inference.Describer``; ``publish(status_dict)`` sends the status (and the
    sentence when there is one); ``clock_ns()`` is the node's clock.
    """

    name = 'describer'

    def __init__(self, describer, buffer, publish, clock_ns, T, queue_size=4,
                 max_edge_gap_s=DEFAULT_MAX_EDGE_GAP_S):
        self.describer, self.buffer, self.publish, self.clock_ns = (describer, buffer, publish,
                                                                    clock_ns)
        self.T, self.max_edge_gap_s = int(T), float(max_edge_gap_s)
        self.queue = JobQueue(queue_size)
        super().__init__()

    def submit(self, job):
        """Queue a job (None is ignored); a full queue gives an ``error`` status."""
        if job is None:
            return
        if job.trigger == 'trajectory':
            for old in self.queue.remove('trajectory', job.t0_ns):
                self.publish(error_status(old, 'superseded: a new trajectory replaced this one '
                                               'before it ended'))
        try:
            self.queue.put(job)
        except OverflowError as e:
            self.publish(error_status(job, f'rejected: {e}'))

    def next_item(self):
        """Return the next job that is due, or None after a short wait."""
        return self.queue.take_due(self.clock_ns(), POLL_S)

    def on_error(self, job, e):
        """Report an unexpected failure of a job as an ``error`` status."""
        self.publish(error_status(job, f'internal error: {type(e).__name__}: {e}'))

    def handle(self, job):
        """Describe one job and publish its status; never raises."""
        if 'error' in job.info:
            self.publish(error_status(job, job.info.pop('error')))
            return
        # Messages that arrived before the window's end may still wait for the executor (the
        # window ends at a marker's arrival): wait until both topics have one from after it.
        try:
            self.buffer.wait_latest(job.t1_ns, self.max_edge_gap_s, self.stopped)
        except SilentTopicError:
            pass  # the stream ended; window() says what is missing
        try:
            frames, joints = self.buffer.window(job.t0_ns, job.t1_ns, self.T,
                                                self.max_edge_gap_s)
        except WindowError as e:
            self.publish(error_status(job, str(e)))
            return
        try:
            d = self.describer.describe(frames[None], joints[None])[0]
        except Exception as e:  # a failed inference must not take the node down
            self.publish(error_status(job, f'{type(e).__name__}: {e}'))
            return
        self.publish(description_status(job, d))


def load_describer(p):
    """Build the ``inference.Describer`` from the node's parameters (raises CheckpointError)."""
    return Describer(p['checkpoint'] or None, device=p['device'], method=str(p['method']),
                     iterations=int(p['iterations']), samples=int(p['samples']),
                     seed=int(p['seed']))


class DescriberNode(Node):
    """Describe the windows its triggers cut (see the module doc); ``DescribeWorker`` infers."""

    def __init__(self):
        super().__init__(NAME)
        p = declare_params(self, PARAMS)
        self.describer = load_describer(p)
        T, dt = int(self.describer.T), float(self.describer.dt)
        self.image_size = int(self.describer.image_size)
        self.triggers = Triggers(T, dt, p['settle_s'], p['triggers'])
        self.buffer = ObservationBuffer(p['buffer_messages'], p['image_topic'],
                                        p['joint_topic'])
        self.pub_sentence = self.create_publisher(String, p['sentence_topic'], 10)
        self.pub_status = self.create_publisher(String, p['status_topic'], STATUS_DEPTH)
        self.worker = DescribeWorker(self.describer, self.buffer, self.send, self.now_ns, T,
                                     p['queue_size'], p['max_edge_gap_s'])
        subscribe_observations(self, self.buffer, p['image_topic'], p['joint_topic'],
                               self.image_size)
        self.create_subscription(String, p['episode_topic'], self.on_marker, 10)
        self.create_subscription(JointTrajectory, p['command_topic'], self.on_trajectory,
                                 10)
        self.create_subscription(Empty, p['request_topic'], self.on_request, 10)
        self.worker.start()
        ckpt = p['checkpoint'] or 'the shipped checkpoint'
        how = ('comparing the plans of every sentence' if p['method'] == 'compare' else
               f'PB fit, {p["iterations"]} iterations x {p["samples"]} samples')
        self.get_logger().info(
            f'describing on {", ".join(p["triggers"])} with {ckpt} ({how}, T={T})')

    def now_ns(self):
        return self.get_clock().now().nanoseconds

    def on_marker(self, msg, info):
        self.worker.submit(self.triggers.on_marker(receive_ns(self, info), msg.data))

    def on_trajectory(self, msg, info):
        if not msg.points:
            return
        last = msg.points[-1].time_from_start
        self.worker.submit(self.triggers.on_trajectory(
            receive_ns(self, info), last.sec + last.nanosec * 1e-9))

    def on_request(self, msg, info):
        self.worker.submit(self.triggers.on_request(receive_ns(self, info)))

    def send(self, d):
        if not self.context.ok():
            return
        text = status_json(d)
        if d['state'] == 'done':
            self.get_logger().info(f'{d["trigger"]}: "{d["sentence"]}" (confidence '
                                   f'{d["confidence"]:.2f})')
            self.pub_sentence.publish(String(data=d['sentence']))
        else:
            self.get_logger().error(f'{d["trigger"]}: {d["reason"]}')
        self.pub_status.publish(String(data=text))

    def close(self):
        self.worker.stop()


def main(argv=None):
    """Run the describer node; exit status 1 with a clear message for a bad checkpoint."""
    return run_node(DescriberNode, NAME, __doc__, PARAMS, argv, executor=SingleThreadedExecutor,
                    fatal=(CheckpointError,))


if __name__ == '__main__':
    sys.exit(main())
