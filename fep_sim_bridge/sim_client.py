"""Talk to a running ``sim_node`` from another node: service calls and scene layouts.

Plain functions on rclpy clients, shared by the demonstrator node and ``fep demo``.  Each takes
the timeout in seconds and the exception type to raise, so that the caller's errors stay its
own.  The caller spins its node on another thread; these calls only wait.
"""

import threading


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
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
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
    from std_srvs.srv import Trigger
    res = call_service(reset, Trigger.Request(), 'resetting the simulator', timeout_s, error)
    if not res.success:
        raise error(res.message)


def scene_matches(scene, seed, grid, sentence):
    """Return whether a ``/sim/scene`` dict is the layout of ``seed``, ``grid``, ``sentence``."""
    return scene is not None and (scene['seed'], scene['grid'], scene['task']) == (
        seed, grid, sentence)
