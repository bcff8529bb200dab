"""Accuracy benchmark on the simulated paper room; see lidar_ips.bench.accuracy.

python benchmarks/accuracy.py --installations 10 --plots docs/img
"""

import sys

from lidar_ips.bench.accuracy import main

if __name__ == "__main__":
    sys.exit(main())
