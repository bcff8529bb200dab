"""The exception tree of lidar-ips.

Every error we raise on purpose derives from ``LidarIpsError``, so a caller can catch
ours without catching programming errors. Boundaries translate foreign exceptions into
these (``raise CaptureError(...) from exc``); the CLI maps them to a message and exit
code 2, the API (later) to HTTP status codes.

    LidarIpsError
    ├── ProtocolError            bytes that are not the X2 protocol (used for strict APIs;
    │                            the streaming decoder counts rejects instead of raising)
    ├── CaptureError             a .x2t/.bin capture that cannot be read or written
    │   ├── CaptureTruncatedError    the file ends inside a record (data up to it is kept)
    │   └── NoPacketsError           a capture or stream without one valid X2 packet
    ├── SiteError                a site document that is invalid (names the field)
    ├── SceneError               a simulator scene or trajectory that cannot be built
    ├── SourceError              a byte source (serial port, file) that failed
    └── EstimationError          the positioning engine cannot produce what was asked
        └── CalibrationError     calibration data that cannot determine the parameters
"""

from __future__ import annotations


class LidarIpsError(Exception):
    """Base of every error lidar-ips raises on purpose."""


class ProtocolError(LidarIpsError):
    """Bytes that violate the YDLIDAR X2 protocol."""


class CaptureError(LidarIpsError):
    """A capture file that cannot be read or written."""


class CaptureTruncatedError(CaptureError):
    """A capture that ends inside a record; ``records_read`` were intact."""

    def __init__(self, message: str, records_read: int, byte_offset: int) -> None:
        super().__init__(message)
        self.records_read = records_read
        self.byte_offset = byte_offset


class NoPacketsError(CaptureError):
    """A capture (or stream) in which not one valid X2 packet was found: empty, noise, or
    not X2 data at all. Garbage is an error, never an empty result."""


class SiteError(LidarIpsError):
    """An invalid site document; the message names the offending field."""


class SceneError(LidarIpsError):
    """A simulator scene or trajectory that cannot be built."""


class SourceError(LidarIpsError):
    """A byte source (serial port, file) that failed."""


class EstimationError(LidarIpsError):
    """The positioning engine cannot produce what was asked."""


class CalibrationError(EstimationError):
    """Calibration data that cannot determine the requested parameters."""
