"""
The ROS 2 adapters (rclpy lives here only): the node, its executor, replay, the benchmark rig.

The node holds parameters, topics and diagnostics; the numbers come from
``roll_forecaster.forecast``.
"""
