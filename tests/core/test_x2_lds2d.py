"""Cross-check of ``lidar_ips.core.x2`` against the independent PyPI decoder lds2d 0.7.0.

lds2d (``kaiaai/lds2d``, a port of the kaiaai/LDS Arduino library) differs by design
(research note sections 1.5, 1.7, 1.8, 3.1): it truncates the angle correction toward zero
to whole 1/64 degree, returns ``floor(Si / 4)`` as an integer distance, reports the
ring-start frequency as ``(CT >> 1) * 0.1`` (0.0 when absent, and on ordinary packets), and
accepts a packet with LSA < FSA as crossing 0 only when FSA > 270 and LSA < 90 degrees
(otherwise it reuses the previous packet's step). Random packets are drawn inside that rule.
One more difference found here: for distance words 1..3 (under 1 mm) lds2d tests the integer
distance, finds 0 and applies no correction; we correct whenever Si > 0 (SDK-doc).
``_try_parse`` is internal API, hence the exact pin ``lds2d==0.7.0`` (dev extra).
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.x2 import (
    MAX_LSN,
    PacketBatch,
    angle_correction_deg,
    decode_bytes,
    decode_packet,
    encode_packet,
)

ydlidar = pytest.importorskip(
    "lds2d.drivers.ydlidar", reason="lds2d==0.7.0 (the dev extra) is not installed"
)

VECTORS_DIR = Path(__file__).parents[1] / "vectors"
VECTORS: list[dict[str, Any]] = json.loads(
    (VECTORS_DIR / "x2_vectors.json").read_text(encoding="utf-8")
)["vectors"]
ANGLE_TOL_DEG = 1 / 64 + 1e-6
"""lds2d truncates the correction to a whole 1/64 degree (note 1.8)."""
WRAP_HI_UNITS = 270 * 64
WRAP_LO_UNITS = 90 * 64


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "x2_vector_generator", VECTORS_DIR / "generate.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


GEN = _load_generator()


class _Replay:
    """A transport for lds2d: serves ``data`` in reads, then raises ``EOFError``.

    ``_packets()`` loops forever on an empty read (note 3.1), so the end must raise.
    """

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._pos = 0

    def read(self, n: int) -> bytes:
        if self._pos >= len(self._data):
            raise EOFError
        out = self._data[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    def write(self, data: bytes) -> int:
        return len(data)

    def close(self) -> None:
        pass


def lds2d_parse(pkt: bytes) -> tuple[int, Any]:
    """``_try_parse`` on a fresh driver (it keeps the previous step between packets)."""
    consumed, result = ydlidar.YDLidarX2X2L(transport=None)._try_parse(bytearray(pkt))
    return int(consumed), result


def lds2d_stream(data: bytes) -> list[Any]:
    """Every packet lds2d's public streaming path yields for ``data``."""
    drv = ydlidar.YDLidarX2X2L(_Replay(data))
    out: list[Any] = []
    try:
        for item in drv._packets():
            out.append(item)
    except EOFError:
        pass
    return out


def assert_packet_agrees(
    angle_deg: Any, distance_mm: Any, freq_hz: float, lds2d_result: Any
) -> None:
    """Our samples of one packet vs lds2d's ``(freq, [ScanPoint...])``."""
    freq, points = lds2d_result
    assert len(points) == len(angle_deg)
    for a, d, p in zip(angle_deg, distance_mm, points, strict=True):
        assert p.dist_mm == math.floor(d)
        if 0.0 < d < 1.0:
            # Si = 1..3: lds2d tests the *integer* distance (0) and skips the correction;
            # we follow SDK-doc (correct whenever Si > 0). Compare before correction.
            first_level = a - float(angle_correction_deg(d))
            assert abs((first_level - p.angle_deg + 180.0) % 360.0 - 180.0) <= 1e-6
        else:
            assert abs((a - p.angle_deg + 180.0) % 360.0 - 180.0) <= ANGLE_TOL_DEG
    # lds2d: (CT >> 1) * 0.1 on ring starts, 0.0 otherwise; ours: (CT >> 1) / 10 or NaN.
    if math.isnan(freq_hz):
        assert freq == 0.0
    else:
        assert freq == pytest.approx(freq_hz, abs=1e-9)


def assert_batch_agrees(batch: PacketBatch, results: list[Any]) -> None:
    assert batch.n_packets == len(results)
    for i, res in enumerate(results):
        sl = batch.packet == i
        assert_packet_agrees(
            batch.angle_deg[sl], batch.distance_mm[sl], float(batch.freq_hz[i]), res
        )


def within_lds2d_wrap_rule(fsa_deg: float, lsa_deg: float) -> bool:
    fsa, lsa = round(fsa_deg * 64), round(lsa_deg * 64)
    return lsa >= fsa or (fsa > WRAP_HI_UNITS and lsa < WRAP_LO_UNITS)


# --------------------------------------------------------------------------- vectors


@pytest.mark.parametrize("vector", VECTORS, ids=[v["name"] for v in VECTORS])
def test_vector_packets_agree_with_lds2d(vector: dict[str, Any]) -> None:
    data = bytes.fromhex(vector["hex"])
    batch, _ = decode_bytes(data)
    for i, p in enumerate(vector["expect"]["packets"]):
        assert within_lds2d_wrap_rule(p["fsa_deg"], p["lsa_deg"]), (
            "lds2d handles this wrap differently (note 1.7): pick other angles for the vector"
        )
        pkt = data[p["offset"] : p["offset"] + 10 + 2 * p["lsn"]]
        consumed, res = lds2d_parse(pkt)
        assert consumed == len(pkt) and res is not None
        sl = batch.packet == i
        assert_packet_agrees(
            batch.angle_deg[sl], batch.distance_mm[sl], float(batch.freq_hz[i]), res
        )


@pytest.mark.parametrize("vector", VECTORS, ids=[v["name"] for v in VECTORS])
def test_vector_streams_agree_with_lds2d(vector: dict[str, Any]) -> None:
    data = bytes.fromhex(vector["hex"])
    batch, _ = decode_bytes(data)
    assert_batch_agrees(batch, lds2d_stream(data))


def test_v6_is_rejected_by_both() -> None:
    v6 = bytes.fromhex(next(v["hex"] for v in VECTORS if v["name"] == "V6"))
    assert lds2d_parse(v6) == (1, None)


def test_stream_with_garbage_and_a_corrupt_packet() -> None:
    # The note's stream test (3.1): 00 13 + V5 + V3 + V6 (corrupt) + V4 -> 3 packets.
    data = b"\x00\x13" + GEN.V5 + GEN.V3 + GEN.V6 + GEN.V4
    results = lds2d_stream(data)
    batch, stats = decode_bytes(data)
    assert len(results) == batch.n_packets == 3
    assert stats.checksum_errors == 1
    assert_batch_agrees(batch, results)


def test_ring_start_frequency_as_lds2d_reports_it() -> None:
    # V5: CT 0x8D -> 7.0 Hz; lds2d computes 70 * 0.1 = 7.000000000000001.
    freq, _ = lds2d_parse(GEN.V5)[1]
    assert freq == pytest.approx(7.0) and decode_packet(GEN.V5).freq_hz == 7.0
    # V1: ring start with CT bits 0: lds2d 0.0, ours "not reported".
    assert lds2d_parse(GEN.V1)[1][0] == 0.0 and decode_packet(GEN.V1).freq_hz is None


# --------------------------------------------------------------------------- random packets


def random_packet(rng: np.random.Generator) -> bytes:
    """A valid packet inside lds2d's wrap rule: LSA >= FSA, or FSA > 270 and LSA < 90."""
    if rng.random() < 0.1:
        units = int(rng.integers(0, 23040))
        ct = (int(rng.integers(0, 128)) << 1) | 1
        return encode_packet(ct, (units << 1) | 1, (units << 1) | 1, [int(rng.integers(0, 65536))])
    lsn = int(rng.integers(1, MAX_LSN + 1))
    if rng.random() < 0.2:
        fsa = int(rng.integers(WRAP_HI_UNITS + 1, 23040))
        lsa = int(rng.integers(0, WRAP_LO_UNITS))
    else:
        fsa = int(rng.integers(0, 23040))
        lsa = int(rng.integers(fsa, 23040))
    words = rng.integers(0, 65536, lsn)
    words[rng.random(lsn) < 0.2] = 0
    ct = int(rng.integers(0, 256)) & 0xFE
    return encode_packet(ct, (fsa << 1) | 1, (lsa << 1) | 1, words)


def test_three_thousand_random_packets_agree_with_lds2d() -> None:
    rng = np.random.default_rng(2024)
    packets = [random_packet(rng) for _ in range(3000)]
    stream = b"".join(packets)
    batch, stats = decode_bytes(stream)
    assert batch.n_packets == 3000 and stats.bytes_skipped == 0
    per_packet = []
    for pkt in packets:
        consumed, res = lds2d_parse(pkt)
        assert consumed == len(pkt) and res is not None
        per_packet.append(res)
    assert_batch_agrees(batch, per_packet)
    # lds2d's streaming path over the whole byte stream yields the same packets.
    streamed = lds2d_stream(stream)
    assert len(streamed) == 3000
    assert all(a[1] == b[1] for a, b in zip(streamed, per_packet, strict=True))


units = st.integers(0, 23039)


@st.composite
def lds2d_compatible_packets(draw: st.DrawFn) -> bytes:
    lsn = draw(st.integers(1, MAX_LSN))
    fsa = draw(units)
    if draw(st.booleans()):
        lsa = draw(st.integers(fsa, 23039))
    else:
        fsa = draw(st.integers(WRAP_HI_UNITS + 1, 23039))
        lsa = draw(st.integers(0, WRAP_LO_UNITS - 1))
    words = draw(st.lists(st.integers(0, 0xFFFF), min_size=lsn, max_size=lsn))
    ct = draw(st.integers(0, 0xFF))
    if ct & 1:
        lsa = fsa  # ring-start shaped
    return encode_packet(ct, (fsa << 1) | 1, (lsa << 1) | 1, words)


@settings(max_examples=300, deadline=None)
@given(lds2d_compatible_packets())
def test_hypothesis_packets_agree_with_lds2d(pkt: bytes) -> None:
    ours = decode_packet(pkt)
    consumed, res = lds2d_parse(pkt)
    assert consumed == len(pkt) and res is not None
    freq = math.nan if ours.freq_hz is None else ours.freq_hz
    assert_packet_agrees(ours.angle_deg, ours.distance_mm, freq, res)
