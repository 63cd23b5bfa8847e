"""What every node's ``main()`` shares: ``--help``, parameters, spin and clean shutdown."""

import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Param:
    """A ROS parameter: default value and the description shown by ``--help`` and ROS tools."""

    default: object
    description: str


def declare_params(node, params):
    """Declare ``params`` ({name: Param}) on ``node`` and return their current values as a dict."""
    from rcl_interfaces.msg import ParameterDescriptor
    values = {}
    for name, p in params.items():
        node.declare_parameter(name, p.default, ParameterDescriptor(description=p.description))
        values[name] = node.get_parameter(name).value
    return values


def help_text(name, doc, params):
    """Usage text of a node: its docstring and every parameter with default and description."""
    lines = [f'usage: {name} [-h] [--ros-args [-p NAME:=VALUE] [--params-file FILE] ...]', '',
             (doc or '').strip(), '', 'parameters:']
    for pname, p in params.items():
        lines.append(f'  {pname} (default: {p.default!r})')
        lines.append(f'      {p.description}')
    return '\n'.join(lines)


def run_node(node_factory, name, doc, params, argv=None, executor=None, fatal=()):
    """Init rclpy, spin the node made by ``node_factory()``, and shut down on Ctrl-C or SIGTERM.

    ``-h``/``--help`` (before ``--ros-args``) prints the node's parameters and exits 0 without
    touching ROS.  An exception of a type in ``fatal`` raised while building the node (a bad
    checkpoint, say) is a user error: ``name: error: message`` on stderr and exit status 1.
    """
    argv = list(sys.argv if argv is None else argv)
    own = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in own or '--help' in own:
        print(help_text(name, doc, params))
        return 0
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    rclpy.init(args=argv)
    node = None
    try:
        try:
            node = node_factory()
        except tuple(fatal) as e:
            print(f'{name}: error: {e}', file=sys.stderr)
            return 1
        ex = executor() if executor else MultiThreadedExecutor(num_threads=4)
        ex.add_node(node)
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
