"""What every node's ``main()`` shares: ``--help``, parameters, spin and clean shutdown.

Also ``receive_ns``: when a message arrived, for every node that times what it hears.
"""

import difflib
import re
import signal
import sys
import threading
from dataclasses import dataclass

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              InvalidTopicNameException)
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.validate_topic_name import validate_topic_name

# Parameters rclpy itself declares or reads from the overrides: never "unknown".
ROS_OWN = ('use_sim_time', 'start_type_description_service')
ROS_OWN_PREFIXES = ('qos_overrides.',)
TYPE_NAMES = {bool: 'true or false', int: 'an integer', float: 'a floating-point number '
              '(with a point: 20.0, not 20)', str: 'a string', list: 'a list'}


class ParamError(ValueError):
    """A parameter value that the node cannot use: ``NODE: error: parameter NAME: ...``."""


@dataclass(frozen=True)
class Param:
    """A ROS parameter: default, description (``--help``, ROS tools) and what it accepts.

    ``low``/``high``: inclusive range, declared as an ``IntegerRange``/``FloatingPointRange``;
    ``choices``: the allowed strings (for a list: of each item); ``check(value)``: a further
    test returning a problem text or None; ``read_only``: the node reads it at start-up only, so
    a change at run time is refused (it could not take effect).
    """

    default: object
    description: str
    low: object = None
    high: object = None
    choices: tuple = None
    check: object = None
    read_only: bool = True

    def problem(self, value):
        """Return why ``value`` is not acceptable, or None."""
        kind = type(self.default)
        if kind is list:
            ok = isinstance(value, (list, tuple)) or type(value).__name__ == 'array'
            item = type(self.default[0]) if self.default else None
            if ok and item is not None:
                ok = all(isinstance(v, item) for v in value)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            return f'must be {TYPE_NAMES[kind]}, got {value!r}'
        if self.low is not None and not self.low <= value <= self.high:
            return f'must be in [{self.low}, {self.high}], got {value}'
        if self.choices is not None:
            bad = [v for v in (value if kind is list else [value]) if v not in self.choices]
            if bad:
                return (f'must be {"some" if kind is list else "one"} of '
                        f'{", ".join(self.choices)}, got {", ".join(map(repr, bad))}')
        return self.check(value) if self.check is not None else None

    def descriptor(self):
        """Return the ``ParameterDescriptor``: description, range, constraints, read-only."""
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.low is not None and isinstance(self.default, int):
            d.integer_range = [IntegerRange(from_value=self.low, to_value=self.high, step=0)]
        elif self.low is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.low),
                                                         to_value=float(self.high), step=0.0)]
        if self.choices is not None:
            d.additional_constraints = f'one of {", ".join(self.choices)}'
        return d


def topic_problem(name):
    """Return why ``name`` is not a valid ROS topic name, or None."""
    try:
        validate_topic_name(name)
    except InvalidTopicNameException as e:
        return f'"{name}" is not a valid topic name ({str(e).splitlines()[0]})'
    return None


def device_problem(name):
    """Return why ``name`` is no torch device this project accepts, or None."""
    if re.fullmatch(r'auto|cpu|mps|cuda(:\d+)?', name):
        return None
    return f'must be auto, cpu, cuda, cuda:N or mps, got "{name}"'


def receive_ns(node, info):
    """When a message arrived, on ``node``'s clock: the middleware's receive stamp if it has one.

    DDS stamps each sample as it arrives (system time); on a busy machine the executor can run
    the callback a second later, which would shift the times a bag or a window is cut by.
    Under sim time (``use_sim_time``) the node's clock is not system time, and its time at the
    callback is used instead, as it is when the middleware gives no stamp.
    """
    clock = node.get_clock()
    stamp = info.get('received_timestamp', 0) if info else 0
    if stamp and not getattr(clock, 'ros_time_is_active', False):
        return int(stamp)
    return clock.now().nanoseconds


def unknown_overrides(names, params):
    """Return one line naming the ``names`` (overrides) that are no parameter in ``params``."""
    unknown = sorted(n for n in names if n not in params and n not in ROS_OWN
                     and not n.startswith(ROS_OWN_PREFIXES))
    if not unknown:
        return None
    hints = []
    for n in unknown:
        close = difflib.get_close_matches(n, list(params), n=1)
        hints.append(f'{n} (did you mean {close[0]}?)' if close else n)
    return (f'unknown parameter{"s" if len(unknown) > 1 else ""} {", ".join(hints)}; the '
            f'parameters are: {", ".join(params)}')


def declare_params(node, params):
    """Declare ``params`` ({name: Param}) on ``node`` and return their current values as a dict.

    Raises ParamError for an override that names no parameter or a value outside what the
    parameter accepts; later ``set_parameters`` calls with such values are refused with the
    reason (a set-parameters callback), as are changes of read-only parameters (by rclpy).
    """
    overrides = getattr(node, '_parameter_overrides', {})
    text = unknown_overrides(overrides, params)
    if text:
        raise ParamError(text)
    values = {}
    for name, p in params.items():
        try:
            node.declare_parameter(name, p.default, p.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as e:
            given = overrides[name].value if name in overrides else p.default
            raise ParamError(f'parameter {name}: {p.problem(given) or e}') from None
        values[name] = node.get_parameter(name).value
        problem = p.problem(values[name])
        if problem:
            raise ParamError(f'parameter {name}: {problem}')

    def on_set(changes):
        for c in changes:
            p = params.get(c.name)
            problem = p.problem(c.value) if p is not None else None
            if problem:
                return SetParametersResult(successful=False, reason=f'{c.name}: {problem}')
        return SetParametersResult(successful=True)
    node.add_on_set_parameters_callback(on_set)
    return values


def help_text(name, doc, params):
    """Usage text of a node: its docstring and every parameter with default and description."""
    lines = [f'usage: {name} [-h] [--ros-args [-p NAME:=VALUE] [--params-file FILE] ...]', '',
             (doc or '').strip(), '', 'parameters:']
    for pname, p in params.items():
        accepts = f', {p.low}..{p.high}' if p.low is not None else ''
        accepts += f', one of {"|".join(p.choices)}' if p.choices else ''
        accepts += ', settable at run time' if not p.read_only else ''
        lines.append(f'  {pname} (default: {p.default!r}{accepts})')
        lines.append(f'      {p.description}')
    return '\n'.join(lines)


def run_node(node_factory, name, doc, params, argv=None, executor=None, fatal=()):
    """Init rclpy, spin the node made by ``node_factory()``, and shut down on Ctrl-C or SIGTERM.

    ``-h``/``--help`` (before ``--ros-args``) prints the node's parameters and exits 0 without
    touching ROS.  A ``ParamError``, or an exception of a type in ``fatal``, raised while building
    the node (a bad parameter or checkpoint, say) is a user error: ``name: error: message`` on
    stderr and exit status 1.
    """
    argv = list(sys.argv if argv is None else argv)
    own = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in own or '--help' in own:
        print(help_text(name, doc, params))
        return 0
    before = catch_first_signal()
    rclpy.init(args=argv)
    node = None
    try:
        try:
            node = node_factory()
        except (ParamError, *fatal) as e:
            print(f'{name}: error: {e}', file=sys.stderr)
            return 1
        ex = executor() if executor else MultiThreadedExecutor(num_threads=4)
        ex.add_node(node)
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            # From here on the process only closes and exits: further Ctrl-C / SIGTERM (as
            # ``timeout -s INT`` sends to the whole process group) must not cut a recorder's
            # bag short, so they are ignored for the rest of the process's life.
            ignore_signals()
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
        if node is None:
            restore_signals(before)   # no node ran: the caller's handlers again
    return 0


def catch_first_signal():
    """Make the first SIGINT or SIGTERM the only one: it ignores both from then on.

    Installed before ``rclpy.init``, whose handlers wake the executor and then chain to this
    one: a SIGINT raises KeyboardInterrupt once (a SIGTERM only shuts the context down), and a
    burst of signals (``timeout -s INT`` sends them to the whole process group) cannot raise a
    second KeyboardInterrupt while the node closes (main thread only; elsewhere nothing).
    Returns the handlers it replaced, for ``restore_signals``.
    """
    if threading.current_thread() is not threading.main_thread():
        return {}

    def first(signum, frame):
        ignore_signals()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in before:
        signal.signal(sig, first)
    return before


def restore_signals(handlers):
    """Put back the handlers ``catch_first_signal`` returned (main thread only)."""
    if threading.current_thread() is threading.main_thread():
        for sig, handler in handlers.items():
            if handler is not None:
                signal.signal(sig, handler)


def ignore_signals():
    """Ignore SIGINT and SIGTERM from now on (in the main thread; elsewhere nothing)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
