"""Test-wide environment: DDS on loopback only, a domain per run, logs in a temp folder."""
import os
import random
import tempfile

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))
os.environ['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='roll_forecaster_roslog_')
