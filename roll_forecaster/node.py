"""Command line ``node`` (``ros2 run roll_forecaster node``): ``ros.node.main``."""

import sys

from roll_forecaster.ros.node import main

if __name__ == '__main__':
    sys.exit(main())
