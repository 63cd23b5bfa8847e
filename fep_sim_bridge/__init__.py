"""PyBullet arm simulator, scripted demonstrator, success test and rosbag2 datasets.

Above ``fep_language_robot.core`` (the shared basics), below the loader, the model and the
nodes; its ``*_node`` modules are nodes (the top layer).
"""

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
