"""ROS 2 controller node of the SLIP hopper: answers each apex state with a touchdown command within its deadline (DLQR, NLQR on surrogates or the exact map, deadbeat)."""
