"""soul_ao: a ROS 2 emulator of SOUL, the adaptive-optics system of the Large Binocular Telescope.

The physics and control core lives in :mod:`soul_ao.physics` and imports no rclpy; the ROS 2 nodes
in :mod:`soul_ao.nodes` are thin adapters over it.
"""

__version__ = "0.1.0"
