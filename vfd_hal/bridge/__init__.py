"""Bridges from the cell's zenoh bus to other middleware: ROS 2 over DDS (`vfd bridge ros2`)."""
