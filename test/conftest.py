"""Fixtures shared by the tests: a simulator, a demonstrator planner, a ROS probe node."""

import signal

import pytest

# A suite started in the background by a non-interactive shell (``make test &``) inherits
# SIGINT ignored, and so would every process it starts; the Ctrl-C tests need it as a user at
# a terminal has it.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope='module')
def sim():
    """Return a headless ``ArmSim``, shared by the tests of a module."""
    from fep_sim_bridge.sim import ArmSim
    s = ArmSim()
    yield s
    s.close()


@pytest.fixture(scope='module')
def planner():
    """Return a demonstrator ``ScriptedPlanner``, shared by the tests of a module."""
    from fep_sim_bridge.demonstrator import ScriptedPlanner
    p = ScriptedPlanner()
    yield p
    p.close()


@pytest.fixture
def probe():
    """Return a ``ros_helpers.Probe`` test node in a private context, closed afterwards."""
    from ros_helpers import Probe
    p = Probe()
    yield p
    p.close()
