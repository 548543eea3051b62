"""The Rerun monitor: subscribes to the bus and logs the robot, the tool head and the task to Rerun."""
