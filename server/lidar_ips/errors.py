"""The exception tree of lidar-ips.

Every error we raise on purpose derives from ``LidarIpsError``, so a caller can catch
ours without catching programming errors. Boundaries translate foreign exceptions into
these (``raise CaptureError(...) from exc``); the CLI maps them to a message and exit
code 2, the API (later) to HTTP status codes.

    LidarIpsError
    ├── ProtocolError            bytes that break a wire protocol: the X2's (strict APIs; the
    │   │                        streaming decoder counts rejects instead of raising) or ours
    │   └── FrameError           a message of the node ingest protocol (docs/protocol.md);
    │       │                    ``code`` is the ErrorCode the gateway reports to the node
    │       ├── FrameMagicError      the first two bytes are not the magic
    │       ├── FrameTruncatedError  fewer bytes than the header says
    │       ├── FrameLengthError     more bytes than the header says, or a header length
    │       │                        that does not fit the type and version
    │       ├── FrameTooLargeError   over the protocol's or the configured size limit
    │       ├── FrameVersionError    a major version we do not speak (closes the socket)
    │       ├── FrameFieldError      a field out of range: type, flags, counts, text
    │       ├── FramePayloadError    a data payload that is not whole X2 packets
    │       └── FrameSequenceError   a valid message at the wrong time (data before hello)
    ├── NodeLinkError            a node's link to a gateway that cannot go on (node client)
    │   ├── NodeAuthError            the gateway refused the node: token or node id
    │   │                            (HTTP 401/403/404, close 4401/4403/4404)
    │   ├── NodeVersionError         the gateway does not speak this protocol major (4426)
    │   └── NodeReplacedError        a newer connection of the same node took over (4409)
    ├── CaptureError             a .x2t/.bin capture that cannot be read or written
    │   ├── CaptureTruncatedError    the file ends inside a record (data up to it is kept)
    │   └── NoPacketsError           a capture or stream without one valid X2 packet
    ├── SiteError                a site document that is invalid (names the field)
    ├── SceneError               a simulator scene or trajectory that cannot be built
    ├── SourceError              a byte source (serial port, file) that failed
    ├── OutputError              an output path that cannot be written, or that names an
    │                            input of the same run (refused before anything is written)
    ├── UsageError               options that cannot be run together, or a value a command
    │                            cannot use (``--smooth`` with ``--method paper``)
    ├── EstimationError          the positioning engine cannot produce what was asked
    │   └── CalibrationError     calibration data that cannot determine the parameters, or a
    │       │                    calibration document that is invalid (names the field)
    │       └── CalibrationMismatchError  a calibration that does not fit the site it is
    │                            applied to (another site, reference ids or kinds differ)
    ├── SettingsError            gateway settings that are invalid (names the setting)
    └── StorageError             the database refused or cannot serve a request
        ├── NotFoundError        no such site, node, reference, calibration, key or run
        ├── ConflictError        the row exists already, or changed under the request
        └── SchemaError          the database schema is older or newer than the code
"""

from __future__ import annotations


class LidarIpsError(Exception):
    """Base of every error lidar-ips raises on purpose."""


class ProtocolError(LidarIpsError):
    """Bytes that violate a wire protocol (the YDLIDAR X2's, or the node ingest protocol)."""


class FrameError(ProtocolError):
    """A message of the node ingest protocol that cannot be accepted.

    ``code`` is the ``lidar_ips.protocol.ErrorCode`` value the gateway reports to the node in
    an ERROR message (an int here so that this leaf module imports nothing).
    """

    code = 0


class FrameMagicError(FrameError):
    """The message does not start with the protocol's magic."""

    code = 1


class FrameTruncatedError(FrameError):
    """The message is shorter than its header (or the fixed header) says."""

    code = 2


class FrameTooLargeError(FrameError):
    """The message is over the protocol's or the configured size limit."""

    code = 3


class FrameVersionError(FrameError):
    """A major version this side does not speak (the socket is closed with 4426)."""

    code = 4


class FrameLengthError(FrameError):
    """Bytes after the declared end, or a header length wrong for the type and version."""

    code = 5


class FrameFieldError(FrameError):
    """A header field out of range: unknown type, reserved flags, counts, text."""

    code = 6


class FramePayloadError(FrameError):
    """A data payload that is not a chain of whole X2 packets matching its packet count."""

    code = 7


class FrameSequenceError(FrameError):
    """A valid message at the wrong point of the conversation (e.g. data before hello)."""

    code = 8


class NodeLinkError(LidarIpsError):
    """A node's link to its gateway that cannot go on; ``close_code`` is the WebSocket close
    code (or the HTTP status of a refused handshake) that ended it, None when unknown."""

    def __init__(self, message: str, close_code: int | None = None) -> None:
        super().__init__(message)
        self.close_code = close_code


class NodeAuthError(NodeLinkError):
    """The gateway refused the node's token or does not know the node: retrying will not help
    until a person fixes the credentials (``lidar-ips node add``)."""


class NodeVersionError(NodeLinkError):
    """The gateway does not speak this node's protocol major version (close code 4426)."""


class NodeReplacedError(NodeLinkError):
    """A newer connection of the same node took over (close code 4409): this one stops."""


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


class OutputError(LidarIpsError):
    """An output that cannot be written safely; the message names the option and the path."""


class UsageError(LidarIpsError):
    """Options that cannot be run together; the message names them and what to do instead."""


class EstimationError(LidarIpsError):
    """The positioning engine cannot produce what was asked."""


class CalibrationError(EstimationError):
    """Calibration data that cannot determine the requested parameters."""


class CalibrationMismatchError(CalibrationError):
    """A calibration applied to a site it was not made for (name, ids or kinds differ)."""


class SettingsError(LidarIpsError):
    """Invalid gateway settings; one line per problem, each naming the setting."""


class StorageError(LidarIpsError):
    """The database refused or cannot serve a request."""


class NotFoundError(StorageError):
    """No such site, node, reference point, calibration, API key or calibration run."""


class ConflictError(StorageError):
    """A row with that identity exists already, or it changed under the request."""


class SchemaError(StorageError):
    """The database schema is not the one this code was written for (says what to run)."""
