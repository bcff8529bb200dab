"""``python -m lidar_ips.cli``: the ``lidar-ips`` command."""

import sys

from lidar_ips.cli import main

sys.exit(main())
