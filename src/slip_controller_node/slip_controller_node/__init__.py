"""ROS 2 controller node of the SLIP hopper: answers each apex state with a touchdown command in time."""
