"""
Data in and out, ROS-free: the ``Series`` dataset, rosbag2 bags, the grid, the input checks.

``grid`` places asynchronous samples on the model's time steps for the live node and the offline
tools alike, so both build the same windows from the same samples.
"""
