"""Raw request bodies for the routes that take a document (site, calibration) as is."""

from __future__ import annotations

from fastapi import Request

from lidar_ips.api.errors import TooLargeError


async def read_body(request: Request, limit: int, what: str) -> bytes:
    """The body, refused (413) past ``limit`` bytes while it streams in: a chunked body has
    no Content-Length for the app's middleware to check first."""
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise TooLargeError(f"{what} over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)
