"""
The ROS 2 adapters (rclpy lives here only): the node, its executor, replay, the view, the rig.

``node`` is the lifecycle node: it declares the parameters (``parameters``), subscribes to the
IMU and gauges, turns each message into a push of ``roll_forecaster.forecast.live`` and each
forecast into the contract's messages (``publishing``, ``outputs``), and reports
``/diagnostics`` (``diagnostics``); it holds no numerics. ``replay`` plays bags, ``view`` is
the Foxglove-friendly plot node, ``executor`` the lean executor both use, ``install`` finds
the colcon install, and ``rig`` runs the installed entry points for ``bench``. The node, replay
and view import only the run time (``roll_forecaster.forecast``) and ``roll_forecaster.data``;
the rig also reads ``roll_forecaster.evaluation.bench_report``.
"""
