"""lidar-ips: indoor positioning from a YDLIDAR X2 and fixed reference targets."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lidar-ips")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
