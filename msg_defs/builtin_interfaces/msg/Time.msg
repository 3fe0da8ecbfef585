# ROS Time: seconds and nanoseconds since the epoch of the clock in use.

int32 sec

uint32 nanosec
