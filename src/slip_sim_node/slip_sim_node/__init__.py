"""ROS 2 simulator node of the SLIP hopper: apex states out, touchdown commands in, step outcomes."""
