"""
Data in and out, ROS-free: the ``Series`` dataset, rosbag2 bags, the grid, the input checks.

The grid places asynchronous samples on the model's time steps for the live node and the offline
tools alike, so both build the same windows from the same samples: ``ticks`` (the grid times and
the interpolation onto them), ``gaps`` (the gap rule: which spacing is a dropout), ``assembler``
(the live windows) and ``segments`` (the offline ones); ``grid`` keeps the old import path of a
few of their names. ``bagread`` reads every bag from its MCAP files (metadata.yaml missing,
stale, or a recording cut off by a crash), ``bagwrite`` writes recordings a killed process leaves
readable and makes cut-off ones whole again; ``bagio`` reads and writes the contract's topics.
"""
