"""Talk to a running ``sim_node`` from another node: scene layouts, the scene and the arm.

Shared by the demonstrator node and ``fep demo``: ``SceneWatcher`` (plain Python) keeps the
latest ``/sim/scene`` and joint state and waits for a scene or for the arm at home;
``lay_out`` sets sim_node's layout parameters, resets it and waits for the new scene.  Each call
takes the timeout in seconds and the exception type to raise, so that the caller's errors stay
its own.  The caller spins its node on another thread; these calls only wait.
"""

import json
import threading
import time

import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from fep_language_robot.core.joints import JOINT_NAMES
from fep_sim_bridge.sim import HOME


def call_service(client, request, what, timeout_s, error=RuntimeError):
    """Call ``client`` with ``request`` and return the response.

    Raises ``error`` naming ``what`` when the service is not there or does not answer within
    ``timeout_s`` seconds.
    """
    timeout_s = float(timeout_s)
    if not client.wait_for_service(timeout_sec=timeout_s):
        raise error(f'{what}: service {client.srv_name} is not available')
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda f: done.set())
    if not done.wait(timeout_s):
        raise error(f'{what}: no answer from {client.srv_name} in {timeout_s:g} s')
    return future.result()


def set_layout(set_params, seed, grid, sentence, timeout_s, error=RuntimeError):
    """Set sim_node's ``seed``, ``grid`` and ``task`` parameters (``set_params``: its client).

    The next ``/sim/reset`` lays out that scene.  Raises ``error`` if sim_node refuses one.
    """
    req = SetParameters.Request()
    req.parameters = [Parameter('seed', value=int(seed)).to_parameter_msg(),
                      Parameter('grid', value=str(grid)).to_parameter_msg(),
                      Parameter('task', value=sentence).to_parameter_msg()]
    res = call_service(set_params, req, 'setting the scene parameters', timeout_s, error)
    bad = [r.reason for r in res.results if not r.successful]
    if bad:
        raise error(f'sim_node refused the parameters: {bad}')


def reset_sim(reset, timeout_s, error=RuntimeError):
    """Call ``/sim/reset`` (``reset``: its ``std_srvs/Trigger`` client); ``error`` if it fails."""
    res = call_service(reset, Trigger.Request(), 'resetting the simulator', timeout_s, error)
    if not res.success:
        raise error(res.message)


def scene_matches(scene, seed, grid, sentence):
    """Return whether a ``/sim/scene`` dict is the layout of ``seed``, ``grid``, ``sentence``."""
    return scene is not None and (scene['seed'], scene['grid'], scene['task']) == (
        seed, grid, sentence)


class SceneWatcher:
    """The latest ``/sim/scene`` dict and joint vector (``JOINT_NAMES`` order), thread-safe.

    ``stamp_ns`` is the header stamp of the latest joint state (None before the first).
    """

    def __init__(self):
        self.scene, self.joints, self.stamp_ns = None, None, None
        self._cond = threading.Condition()

    def on_scene(self, text):
        """Take the text of a ``/sim/scene`` message; raise ValueError if it is not JSON."""
        try:
            scene = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f'a /sim/scene that is not JSON: {e}') from None
        with self._cond:
            self.scene = scene
            self._cond.notify_all()

    def on_joints(self, names, positions, stamp_ns=None):
        """Take a joint state; kept only when it holds every joint of ``JOINT_NAMES``."""
        pos = dict(zip(names, positions))
        if all(n in pos for n in JOINT_NAMES):
            with self._cond:
                self.joints = np.array([pos[n] for n in JOINT_NAMES])
                self.stamp_ns = stamp_ns
                self._cond.notify_all()

    def clear(self):
        """Forget the scene and joints (before a reset: those from before may linger)."""
        with self._cond:
            self.scene, self.joints = None, None

    def wait_scene(self, ok, timeout_s, error=RuntimeError):
        """Return the first scene for which ``ok(scene)`` holds; ``error`` after ``timeout_s``."""
        with self._cond:
            if not self._cond.wait_for(lambda: self.scene is not None and ok(self.scene),
                                       float(timeout_s)):
                raise error(f'no matching /sim/scene within {float(timeout_s)} s')
            return self.scene

    def wait_stamp(self, t_ns, timeout_s, error=RuntimeError, stopping=None):
        """Wait for a joint state stamped at ``t_ns`` or later: the simulator got that far.

        Raises ``error`` after ``timeout_s`` (or when ``stopping``, an Event, is set).
        """
        deadline = time.monotonic() + float(timeout_s)
        with self._cond:
            while self.stamp_ns is None or self.stamp_ns < t_ns:
                left = deadline - time.monotonic()
                if left <= 0 or (stopping is not None and stopping.is_set()):
                    behind = ('no /joint_states' if self.stamp_ns is None else
                              f'the last /joint_states is {(t_ns - self.stamp_ns) / 1e9:.2f} s '
                              'short of it')
                    raise error(f'the simulator did not reach the end of the episode within '
                                f'{float(timeout_s):g} s ({behind})')
                self._cond.wait(min(left, 0.05))

    def wait_home(self, tolerance, timeout_s, error=RuntimeError, stopping=None):
        """Wait for a joint state within ``tolerance`` of ``HOME``; ``error`` after ``timeout_s``.

        ``stopping``: an Event that ends the wait early (the error is raised then too).
        """
        deadline = time.monotonic() + float(timeout_s)
        err = None
        with self._cond:
            while True:
                if self.joints is not None:
                    err = float(np.max(np.abs(self.joints - np.array(HOME))))
                    if err <= tolerance:
                        return
                left = deadline - time.monotonic()
                if left <= 0 or (stopping is not None and stopping.is_set()):
                    break
                self._cond.wait(min(left, 0.05))
        if err is None:
            raise error('no /joint_states from the simulator')
        raise error(f'the arm is {err:.3f} from its home pose (tolerance {tolerance}); '
                    'reset the simulator first')


def lay_out(set_params, reset, watcher, seed, grid, sentence, timeout_s, error=RuntimeError):
    """Lay out the scene of (seed, grid, sentence) in sim_node and return the new scene dict.

    Sets sim_node's layout parameters (``set_params``: its SetParameters client), calls
    ``/sim/reset`` (``reset``) and waits until ``watcher`` has the matching scene.
    """
    set_layout(set_params, seed, grid, sentence, timeout_s, error)
    watcher.clear()
    reset_sim(reset, timeout_s, error)
    return watcher.wait_scene(lambda s: scene_matches(s, seed, grid, sentence), timeout_s, error)
