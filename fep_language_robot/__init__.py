"""Language-grounded robot planning by active inference (ROS 2 package ``fep_language_robot``)."""

import os
import sys

# The ROS wheels from PyPI do not set AMENT_PREFIX_PATH; ament_index_python needs it.
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

__version__ = '0.1.0'
