"""The robot's joints in the model's order, their limits, and the one place for normalisation.

The arm is the Franka Panda with ``panda_joint3`` and ``panda_joint5`` locked: five rotary joints
and the gripper.  The gripper is reported as ``panda_finger_joint1``, one finger's opening in
metres (0 closed .. 0.04 open; the fingers are coupled).  In this project's simulator and its
bags it is the commanded opening, the value a position controller replays to the same effect
(see ``fep_sim_bridge.sim``).

The model sees every joint normalised to [0, 1] by per-joint ranges (low, high).  Datasets compute
the ranges from their data (see ``fep_language_robot.data``) and checkpoints store them, so that
a plan is de-normalised with exactly the ranges the model was trained with.
"""

import numpy as np

JOINT_NAMES = ('panda_joint1', 'panda_joint2', 'panda_joint4', 'panda_joint6', 'panda_joint7',
               'panda_finger_joint1')
# Hardware limits (radians; metres for the finger), from the Panda URDF in pybullet_data.
JOINT_LIMITS = np.array([[-2.967, 2.967], [-1.833, 1.833], [-3.142, 0.0], [-0.087, 3.822],
                         [-2.967, 2.967], [0.0, 0.04]], dtype=np.float64)


def normalise(q, ranges):
    """Map joint values (..., J) to [0, 1] per joint with ``ranges`` (J, 2) of (low, high)."""
    lo, hi = ranges[..., 0], ranges[..., 1]
    return (q - lo) / (hi - lo)


def denormalise(x, ranges):
    """Map normalised joint values (..., J) back to radians and metres."""
    lo, hi = ranges[..., 0], ranges[..., 1]
    return lo + x * (hi - lo)
