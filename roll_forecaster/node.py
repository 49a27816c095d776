"""Command line ``node`` (``ros2 run roll_forecaster node``): ``ros.node.main``."""

import sys

from roll_forecaster import threads

threads.limit()  # one BLAS/OpenMP thread (ROLL_FORECASTER_THREADS), before numpy loads

from roll_forecaster.ros.node import main  # noqa: E402 (after the limit)

if __name__ == '__main__':
    sys.exit(main())
