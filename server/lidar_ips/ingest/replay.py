"""Replay a capture file through the decoder: packet batches or revolutions, in order."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

from lidar_ips.core.x2 import (
    DecodeStats,
    PacketBatch,
    Revolution,
    RevolutionAssembler,
    StreamDecoder,
    require_packets,
)
from lidar_ips.ingest.file_source import CaptureFormat, FileSource

logger = logging.getLogger(__name__)

GROUP_BYTES = 1 << 16


@dataclass
class Replay:
    """Decode one capture file; iterate :meth:`batches` or :meth:`revolutions` once.

    After iterating, ``stats`` holds the decoder's counters and ``damage`` the damage
    message (None when intact): the file's (framing, truncation) and the record times the
    decoder did not believe. A capture without one valid X2 packet raises
    ``NoPacketsError`` at the end of the iteration. ``fmt`` forces the format (``-``,
    standard input, has no suffix to tell); None follows the suffix (``FileSource``).
    """

    path: str | os.PathLike[str]
    fmt: CaptureFormat | str | None = None
    stats: DecodeStats = field(default_factory=DecodeStats)
    damage: str | None = None

    def batches(self) -> Iterator[PacketBatch]:
        source = FileSource(self.path, self.fmt)
        dec = StreamDecoder(stats=self.stats)
        group: list[tuple[bytes, int | None]] = []
        size = 0
        # Records are fed in groups: a decoding pass has a fixed cost (~90 us), so one pass
        # per ~64 KiB instead of per record makes replay several times faster.
        for t_us, data in source:
            group.append((data, t_us))
            size += len(data)
            if size >= GROUP_BYTES:
                batch = dec.feed_many(group)
                group, size = [], 0
                if batch.n_packets:
                    yield batch
        if group:
            batch = dec.feed_many(group)
            if batch.n_packets:
                yield batch
        tail = dec.finish()
        if tail.n_packets:
            yield tail
        notes = [n for n in (source.damage, dec.clock.describe()) if n]
        self.damage = "; ".join(notes) if notes else None
        if dec.clock.rejected:
            logger.warning("%s: %s", source.name, dec.clock.describe())
        require_packets(dec.stats, source.name)

    def revolutions(self) -> Iterator[Revolution]:
        asm = RevolutionAssembler(stats=self.stats)
        for batch in self.batches():
            yield from asm.push(batch)
        yield from asm.finish()
