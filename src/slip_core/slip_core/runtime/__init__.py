"""Run-time logic with a clock in it, without ROS: the simulator loop, the solve runner, monitoring, topics."""
