"""The rclpy nodes: thin adapters from topics and parameters to the numeric core."""
