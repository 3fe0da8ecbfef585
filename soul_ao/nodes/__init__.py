"""The ROS 2 side of soul_ao: rclpy nodes that are thin adapters over the physics core.

- the topic convention itself (frame-tagged std_msgs/Float32MultiArray, single frames and batches)
  lives below both the nodes and the bag layer, in :mod:`soul_ao.frame_messages` (no ROS needed).
- :mod:`soul_ao.nodes.ros_env`: what makes the ROS 2 wheels from PyPI usable (ament index
  search path, ROS domain, RMW) and the ``ros2 run`` executable lookup.

Importing this package imports no rclpy; each node module does, when it is run.
"""
