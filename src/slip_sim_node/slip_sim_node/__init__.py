"""ROS 2 simulator node of the SLIP hopper: publishes apex states with deadlines, applies touchdown commands, reports step outcomes."""
