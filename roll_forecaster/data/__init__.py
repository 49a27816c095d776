"""
Data in and out, ROS-free: the ``Series`` dataset, rosbag2 bags, the grid, the input checks.

``grid`` places asynchronous samples on the model's time steps for the live node and the offline
tools alike, so both build the same windows from the same samples. ``bagfile`` reads every bag
from its MCAP files (metadata.yaml missing, stale, or a recording cut off by a crash) and writes
recordings a killed process leaves readable; ``bagio`` reads and writes the contract's topics.
"""
