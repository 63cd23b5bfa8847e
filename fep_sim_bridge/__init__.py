"""PyBullet arm simulator, scripted demonstrator and rosbag2 datasets."""

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
