"""Command line ``view`` (``ros2 run roll_forecaster view``): ``ros.view.main``."""

import sys

from roll_forecaster.ros.view import main

if __name__ == '__main__':
    sys.exit(main())
