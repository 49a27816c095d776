"""Command line ``replay`` (``ros2 run roll_forecaster replay``): ``ros.replay.main``."""

import sys

from roll_forecaster.ros.replay import main

if __name__ == '__main__':
    sys.exit(main())
