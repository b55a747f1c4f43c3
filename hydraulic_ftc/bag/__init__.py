"""Recording a simulated run as a rosbag2 bag (version 9, MCAP storage)."""
