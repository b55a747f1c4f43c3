"""Finite-time output-feedback position control of a hydraulic manipulator, for ROS 2.

The numeric core (model, hydraulics, controller, observer, trajectories) imports
no rclpy; the ROS nodes, the offline simulator and the bag tools all call it.
"""

__version__ = "0.1.0"
