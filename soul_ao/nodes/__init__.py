"""The ROS 2 side of soul_ao: rclpy nodes that are thin adapters over the physics core.

- :mod:`soul_ao.nodes.messages`: the topic convention (std_msgs/Float32MultiArray whose leading
  size-1 dimension carries the loop frame number), its checks, a frame tracker and a pure-python
  CDR codec for raw subscriptions and bags.
- :mod:`soul_ao.nodes.ros_env`: what makes the ROS 2 wheels from PyPI usable (ament index
  search path, ROS domain, RMW) and the ``ros2 run`` executable lookup.

Importing this package imports no rclpy; each node module does, when it is run.
"""
