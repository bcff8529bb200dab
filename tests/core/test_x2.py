"""Tests of ``lidar_ips.core.x2``: golden vectors, checksums, angles, frames, revolutions,
sample times, and properties (round trip, chunk invariance, garbage, counters).

The golden vectors (``tests/vectors/x2_vectors.json``) and the reference decoder used as an
oracle here come from ``tests/vectors/generate.py``, which shares no code with the decoder.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import sys
from functools import reduce
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidar_ips.core.x2 import (
    MAX_LSN,
    MAX_SAMPLE_GAP_S,
    MIN_REVOLUTION_SAMPLES,
    SAMPLE_RATE_HZ,
    DecodeStats,
    PacketBatch,
    Revolution,
    RevolutionAssembler,
    StreamDecoder,
    angle_correction_deg,
    angle_to_raw,
    checksum,
    decode_bytes,
    decode_packet,
    encode_packet,
    raw_to_angle_deg,
    require_packets,
    ring_start_packet,
    room_to_x2_angle_deg,
    x2_to_room_bearing_deg,
)
from lidar_ips.errors import NoPacketsError, ProtocolError

pytestmark = pytest.mark.kernel  # the decoder is kernels: also run in plain Python
VECTORS_DIR = Path(__file__).parents[1] / "vectors"
ANGLE_TOL_DEG = 1e-6  # the JSON rounds angles to 6 decimals


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "x2_vector_generator", VECTORS_DIR / "generate.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


GEN = _load_generator()
DOC: dict[str, Any] = json.loads((VECTORS_DIR / "x2_vectors.json").read_text(encoding="utf-8"))
VECTORS: dict[str, dict[str, Any]] = {v["name"]: v for v in DOC["vectors"]}
COUNTERS = {  # JSON counter -> DecodeStats field
    "packets": "packets",
    "checksum_errors": "checksum_errors",
    "lsn_errors": "lsn_errors",
    "checkbit_errors": "checkbit_errors",
    "truncated_packets": "truncated_packets",
    "bytes_skipped": "bytes_skipped",
    "info_frames": "info_frames",
    "revolutions": "ring_starts",
}


def vector_bytes(name: str) -> bytes:
    return bytes.fromhex(VECTORS[name]["hex"])


def wrapped_diff(a: Any, b: Any) -> Any:
    """|a - b| on the circle, degrees."""
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def packets_of(batch: PacketBatch, data: bytes) -> list[dict[str, Any]]:
    out = []
    for i in range(batch.n_packets):
        off = int(batch.offset[i])
        freq = float(batch.freq_hz[i])
        out.append(
            {
                "offset": off,
                "ct": int(batch.ct[i]),
                "lsn": int(batch.lsn[i]),
                "ring_start": bool(batch.ring_start[i]),
                "freq_hz": None if math.isnan(freq) else freq,
                "fsa_deg": float(batch.fsa_deg[i]),
                "lsa_deg": float(batch.lsa_deg[i]),
                "checksum": int.from_bytes(data[off + 8 : off + 10], "little"),
            }
        )
    return out


def counters_of(stats: DecodeStats) -> dict[str, int]:
    return {k: int(getattr(stats, f)) for k, f in COUNTERS.items()}


def assert_matches(batch: PacketBatch, stats: DecodeStats, data: bytes, expect: Any) -> None:
    """Decoder output equals an ``expect`` block (vector file or reference decoder)."""
    assert packets_of(batch, data) == expect["packets"]
    samples = np.asarray(expect["samples"], np.float64).reshape(-1, 2)
    assert batch.n_samples == samples.shape[0]
    assert np.all(wrapped_diff(batch.angle_deg, samples[:, 0]) <= ANGLE_TOL_DEG)
    assert np.array_equal(batch.distance_mm, samples[:, 1])
    assert counters_of(stats) == expect["counters"]


def assert_same_batches(a: PacketBatch, b: PacketBatch) -> None:
    """Bit-for-bit equal (NaN == NaN)."""
    for name in PacketBatch.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


# --------------------------------------------------------------------------- golden vectors


def test_vector_file_is_the_generators_output() -> None:
    text = (VECTORS_DIR / "x2_vectors.json").read_text(encoding="utf-8")
    assert text == GEN.render(), "run: .venv/bin/python tests/vectors/generate.py"


def test_vector_file_layout_is_plain() -> None:
    assert DOC["angle_decimals"] == 6
    for v in DOC["vectors"]:
        assert set(v) == {"name", "why", "hex", "expect"}
        assert set(v["expect"]) == {"packets", "samples", "counters"}
        assert set(v["expect"]["counters"]) == set(COUNTERS)
    assert len(VECTORS) == len(DOC["vectors"])  # names are unique


def test_vectors_cover_the_required_cases() -> None:
    c = {n: v["expect"]["counters"] for n, v in VECTORS.items()}
    assert {"V1", "V2", "V3", "V4", "V5", "V6", "V7"} <= set(VECTORS)
    assert c["V6"]["checksum_errors"] == 1
    assert c["truncated_packet"]["truncated_packets"] == 1
    assert c["a5_power_on_frames"]["info_frames"] == 2
    assert c["lsn_zero"]["lsn_errors"] == 1
    assert c["lsn_over_40"]["lsn_errors"] == 2
    assert c["checkbit_rejection"]["checkbit_errors"] == 2
    assert c["multi_revolution"]["revolutions"] == 4
    assert c["aa_aa_55"]["bytes_skipped"] == 3


@pytest.mark.parametrize("name", list(VECTORS))
def test_vector_decodes_as_expected(name: str) -> None:
    data = vector_bytes(name)
    batch, stats = decode_bytes(data)
    assert_matches(batch, stats, data, VECTORS[name]["expect"])
    assert stats.bytes_in == len(data)


@pytest.mark.parametrize("name", list(VECTORS))
def test_vector_decodes_identically_byte_by_byte(name: str) -> None:
    data = vector_bytes(name)
    whole, whole_stats = decode_bytes(data)
    dec = StreamDecoder()
    parts = [dec.feed(data[i : i + 1]) for i in range(len(data))]
    parts.append(dec.finish())
    assert_same_batches(PacketBatch.concat(parts), whole)
    assert dec.stats == whole_stats


def test_v7_device_capture_nonzero_samples_match_the_note() -> None:
    batch, _ = decode_bytes(vector_bytes("V7"))
    nz = batch.valid
    want = np.array(GEN.NOTE_V7_NONZERO)
    assert np.all(wrapped_diff(batch.angle_deg[nz], want[:, 0]) <= 5.1e-5)
    assert np.array_equal(batch.distance_mm[nz], want[:, 1])
    assert batch.n_packets == 2 and bool(batch.ring_start[0])
    assert batch.fsa_deg[1] == pytest.approx(351.6875) and batch.lsa_deg[1] == 10.234375


@pytest.mark.parametrize("name", ["V1", "V2", "V3", "V4", "V5"])
def test_decode_packet_on_single_packet_vectors(name: str) -> None:
    data = vector_bytes(name)
    p = decode_packet(data)
    want = VECTORS[name]["expect"]["packets"][0]
    got = {
        "offset": 0,
        "ct": p.ct,
        "lsn": p.lsn,
        "ring_start": p.ring_start,
        "freq_hz": p.freq_hz,
        "fsa_deg": p.fsa_deg,
        "lsa_deg": p.lsa_deg,
        "checksum": p.checksum,
    }
    assert got == want
    samples = np.array(VECTORS[name]["expect"]["samples"])
    assert np.all(wrapped_diff(p.angle_deg, samples[:, 0]) <= ANGLE_TOL_DEG)


# --------------------------------------------------------------------------- note's numbers


def test_checksum_of_the_sdk_zero_packet() -> None:
    # 0x55AA ^ 0xAE53 ^ 0x0000 ^ 0x0101 ^ 0xAE53 = 0x54AB (note 1.6).
    assert checksum(0x01, 1, 0xAE53, 0xAE53, [0]) == 0x54AB
    assert vector_bytes("V1")[8:10] == b"\xab\x54"


def test_checksum_chain_of_v3() -> None:
    samples = [0x0000, 0x01E0, 0x026D, 0x07D0, 0x0FA1, 0x1F42, 0x3E83, 0x7D00]
    # The chain printed in the note, section 3.3, in its order.
    steps = [0x0501, *samples, 0x0800, 0x0881]
    want = [0x50AB, 0x50AB, 0x514B, 0x5326, 0x54F6, 0x5B57, 0x4415, 0x7A96, 0x0796, 0x0F96]
    want += [0x0717]
    chain = [0x55AA]
    for w in steps:
        chain.append(chain[-1] ^ w)
    assert chain[1:] == want
    assert checksum(0x00, 8, 0x0501, 0x0881, samples) == 0x0717
    # Order is irrelevant and the CS field of V3 holds it.
    assert checksum(0x00, 8, 0x0501, 0x0881, samples[::-1]) == 0x0717
    assert reduce(lambda a, b: a ^ b, samples, 0x55AA ^ 0x0501 ^ 0x0800 ^ 0x0881) == 0x0717
    assert vector_bytes("V3")[8:10] == b"\x17\x07"


def test_checksum_uses_the_full_ct_byte() -> None:
    # V5: CT 0x8D; masking CT to bit 0 (the SDK-doc sample code) would give another value.
    assert checksum(0x8D, 1, 0x0041, 0x0041, [0]) == 0x5427
    assert checksum(0x01, 1, 0x0041, 0x0041, [0]) != 0x5427


@pytest.mark.parametrize(
    ("d_mm", "want_deg", "tol"),
    [(1000.0, -6.7622, 5e-5), (8000.0, -7.8374, 5e-5), (120.0, 2.365, 5e-4), (155.3, 0.0, 1e-12)],
)
def test_angle_correction_values(d_mm: float, want_deg: float, tol: float) -> None:
    assert float(angle_correction_deg(d_mm)) == pytest.approx(want_deg, abs=tol)


def test_angle_correction_zero_distance_and_shape() -> None:
    out = angle_correction_deg(np.array([[0.0, 500.0], [-1.0, 2000.5]]))
    assert out.shape == (2, 2)
    assert out[0, 0] == 0.0 and out[1, 0] == 0.0
    assert out[0, 1] == pytest.approx(-5.5275, abs=5e-5)
    assert out[1, 1] == pytest.approx(-7.3774, abs=5e-5)


def test_sdk_doc_angle_example() -> None:
    p = decode_packet(vector_bytes("V2"))
    assert p.fsa_deg == 223.78125 and p.lsa_deg == 243.46875
    assert p.lsn == 40 and p.distance_mm[0] == 1000.0 and p.distance_mm[-1] == 8000.0
    assert p.angle_deg[0] == pytest.approx(217.0191, abs=5e-5)
    assert p.angle_deg[-1] == pytest.approx(235.6313, abs=5e-5)
    # Zero distances get no correction: pure interpolation over LSN - 1 = 39 steps.
    step = (243.46875 - 223.78125) / 39
    assert p.angle_deg[1:-1] == pytest.approx(223.78125 + step * np.arange(1, 39), abs=1e-9)


def test_angle_fields() -> None:
    assert angle_to_raw(10.0) == 0x0501 and angle_to_raw(17.0) == 0x0881
    assert angle_to_raw(360.0) == angle_to_raw(0.0) == 1
    assert raw_to_angle_deg(0xAE53) == 348.640625
    assert raw_to_angle_deg(angle_to_raw(223.78125)) == 223.78125


# --------------------------------------------------------------------------- decode_packet


def _with_byte(data: bytes, i: int, value: int) -> bytes:
    return data[:i] + bytes([value]) + data[i + 1 :]


V3 = bytes.fromhex(VECTORS["V3"]["hex"])


@pytest.mark.parametrize(
    ("packet", "message"),
    [
        (V3[:9], r"too short: 9 bytes"),
        (_with_byte(V3, 0, 0xAB), r"bad header ab55"),
        (GEN.build_packet(0, 1, 1, []), r"LSN 0 outside 1\.\.40"),
        (GEN.build_packet(0, 1, 1, [0] * 41), r"LSN 41 outside"),
        (V3 + b"\x00\x00", r"length 28 does not match LSN 8 \(26\)"),
        (_with_byte(V3, 4, V3[4] & 0xFE), r"check bit"),
        (_with_byte(V3, 6, V3[6] & 0xFE), r"check bit"),
        (vector_bytes("V6"), r"checksum mismatch: field 0x0717, computed 0x0716"),
    ],
)
def test_decode_packet_names_the_problem(packet: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        decode_packet(packet)


def test_decode_packet_never_returns_a_packet_hidden_in_the_samples() -> None:
    # A corrupt packet whose samples hold a valid V1 must be reported, not replaced by V1.
    data = vector_bytes("corrupt_packet_hiding_valid_packet")
    corrupt = data[: 10 + 2 * data[3]]
    with pytest.raises(ProtocolError, match="checksum mismatch"):
        decode_packet(corrupt)
    valid = vector_bytes("false_header_in_samples")[: len(corrupt)]
    p = decode_packet(valid)
    assert p.lsn == corrupt[3] and not p.ring_start


def test_encode_packet_rejects_bad_input() -> None:
    with pytest.raises(ProtocolError, match="LSN"):
        encode_packet(0, 1, 1, [])
    with pytest.raises(ProtocolError, match="LSN"):
        encode_packet(0, 1, 1, [0] * (MAX_LSN + 1))
    with pytest.raises(ProtocolError, match="CT"):
        encode_packet(256, 1, 1, [0])
    with pytest.raises(ProtocolError, match="sample words"):
        encode_packet(0, 1, 1, [65536])


def test_ring_start_packet() -> None:
    p = decode_packet(ring_start_packet(348.640625))
    assert p.ring_start and p.freq_hz is None and p.lsn == 1 and p.fsa_deg == 348.640625
    assert ring_start_packet(348.640625) == vector_bytes("V1")
    q = decode_packet(ring_start_packet(0.5, freq_hz=7.0))
    assert q.ct == 0x8D and q.freq_hz == 7.0
    assert ring_start_packet(0.5, freq_hz=7.0) == vector_bytes("V5")


# --------------------------------------------------------------------------- frames


def test_x2_to_room_bearing_examples() -> None:
    # X2 angles grow clockwise seen from above; room bearings counter-clockwise from +x.
    assert float(x2_to_room_bearing_deg(0.0, 30.0)) == 30.0
    assert float(x2_to_room_bearing_deg(90.0, 90.0)) == 0.0  # 0 mark at +y, 90 cw -> +x
    assert float(x2_to_room_bearing_deg(90.0, 0.0)) == 270.0  # 0 mark at +x, 90 cw -> -y
    out = x2_to_room_bearing_deg(np.array([[10.0, 350.0]]), 0.0)
    assert out.shape == (1, 2) and out.tolist() == [[350.0, 10.0]]


def test_room_to_x2_geometry() -> None:
    # A node at the origin, heading 120 deg; a target at room (x, y) = (0, -1000): bearing 270.
    heading = 120.0
    bearing = math.degrees(math.atan2(-1000.0, 0.0)) % 360.0
    a = float(room_to_x2_angle_deg(bearing, heading))
    assert a == pytest.approx((heading - 270.0) % 360.0)
    # Going round the X2 clockwise turns the room bearing clockwise (decreasing).
    b1 = float(x2_to_room_bearing_deg(a, heading))
    b2 = float(x2_to_room_bearing_deg(a + 5.0, heading))
    assert (b1 - b2) % 360.0 == pytest.approx(5.0)


@given(st.floats(-720.0, 720.0, allow_nan=False), st.floats(-720.0, 720.0, allow_nan=False))
def test_frame_conversions_are_inverse(a: float, heading: float) -> None:
    b = x2_to_room_bearing_deg(a, heading)
    assert 0.0 <= float(b) <= 360.0
    assert float(wrapped_diff(room_to_x2_angle_deg(b, heading), a)) < 1e-9
    assert (
        float(wrapped_diff(x2_to_room_bearing_deg(room_to_x2_angle_deg(a, heading), heading), a))
        < 1e-9
    )


# --------------------------------------------------------------------------- stream builders


def ordinary(fsa: float, lsa: float, words: list[int]) -> bytes:
    return encode_packet(0x00, angle_to_raw(fsa), angle_to_raw(lsa), words)


def ring(angle: float, freq_hz: float | None = None) -> bytes:
    return ring_start_packet(angle, freq_hz)


# --------------------------------------------------------------------------- sample times


def test_raw_stream_times() -> None:
    a = ordinary(10.0, 14.0, [4000] * 5)
    b = ordinary(15.0, 17.0, [4000] * 3)
    batch, _ = decode_bytes(ring(5.0) + a + ring(14.5) + b)
    # ring(0) a0..a4 ring(5) b5..b7: the ring sample takes the next ordinary sample's time.
    k = [0, 0, 1, 2, 3, 4, 5, 5, 6, 7]
    np.testing.assert_allclose(batch.t_s, np.array(k) / SAMPLE_RATE_HZ, rtol=0, atol=1e-12)


def test_timed_records_anchor_at_first_packet_starting_in_each() -> None:
    p1 = ordinary(10.0, 14.0, [4000] * 5)
    p2 = ordinary(15.0, 19.0, [4000] * 5)
    p3 = ordinary(20.0, 24.0, [4000] * 5)
    p4 = ordinary(25.0, 45.0, [4000] * 21)
    p5 = ordinary(46.0, 50.0, [4000] * 5)
    cut2 = len(p2) // 2  # p2 straddles records 1 and 2
    cut4 = len(p4) // 3  # p4 starts in record 2, record 3 holds its middle only
    records = [
        (10_000, p1 + p2[:cut2]),
        (20_000, p2[cut2:] + p3 + p4[:cut4]),
        (50_000, p4[cut4 : 2 * cut4]),
        (90_000, p4[2 * cut4 :] + p5),
    ]  # plausible times (RecordClock): within 0.1 s of each other
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed(d, t) for t, d in records] + [dec.finish()])
    r = 1.0 / SAMPLE_RATE_HZ
    want = np.concatenate(
        [
            0.01 + np.arange(5) * r,  # p1: record 1
            0.01 + (5 + np.arange(5)) * r,  # p2 started in record 1: continues its anchor
            0.02 + np.arange(5) * r,  # p3: first packet starting in record 2
            0.02 + (5 + np.arange(21)) * r,  # p4 started in record 2; record 3 has no start
            0.09 + np.arange(5) * r,  # p5: first packet starting in record 4
        ]
    )
    np.testing.assert_allclose(batch.t_s, want, rtol=0, atol=1e-12)
    # The same records split further (first piece keeps the timestamp) give the same bits.
    dec2 = StreamDecoder()
    parts = []
    for t, d in records:
        for j in range(0, len(d), 7):
            parts.append(dec2.feed(d[j : j + 7], t if j == 0 else None))
    parts.append(dec2.finish())
    assert_same_batches(PacketBatch.concat(parts), batch)


def test_record_starting_with_a_ring_start() -> None:
    dec = StreamDecoder()
    a = dec.feed(ordinary(300.0, 304.0, [4000] * 5), 0)
    b = dec.feed(ring(340.0) + ordinary(341.0, 345.0, [4000] * 5), 30_000)
    assert a.t_s[-1] == pytest.approx(4 / SAMPLE_RATE_HZ)
    # The ring sample and the next ordinary sample both get the record's time.
    np.testing.assert_allclose(b.t_s, 0.03 + np.array([0, 0, 1, 2, 3, 4]) / SAMPLE_RATE_HZ)


def test_raw_bytes_after_records_continue_the_last_anchor() -> None:
    dec = StreamDecoder()
    dec.feed(ordinary(0.0, 4.0, [4000] * 5), 20_000)
    later = dec.feed(ordinary(5.0, 9.0, [4000] * 5))
    np.testing.assert_allclose(later.t_s, 0.02 + (5 + np.arange(5)) / SAMPLE_RATE_HZ)


# --------------------------------------------------------------------------- revolutions


def _revolutions(chunks: list[bytes]) -> list[Revolution]:
    dec = StreamDecoder()
    asm = RevolutionAssembler(min_samples=1)  # toy revolutions of a few samples
    out: list[Revolution] = []
    for c in chunks:
        out += asm.push(dec.feed(c))
    out += asm.push(dec.finish())
    out += asm.finish()
    return out


def test_revolutions_split_on_ring_start_only() -> None:
    lead = ordinary(300.0, 339.0, [4000] * 40)  # before the first ring start
    stream = (
        lead
        + ring(340.0, 6.0)
        + ordinary(341.0, 359.0, [4000] * 19)
        + ordinary(0.0, 20.0, [4000] * 21)  # angle drops by 359: no split
        + ordinary(100.0, 120.0, [4000] * 21)
        + ring(150.0)  # a ring start at 150 deg still splits
        + ordinary(151.0, 170.0, [4000] * 20)
        + ring(171.0, 7.0)
        + ordinary(172.0, 181.0, [4000] * 10)
    )
    revs = _revolutions([stream])
    assert [r.index for r in revs] == [0, 1, 2, 3]
    assert [r.complete for r in revs] == [False, True, True, False]
    assert [r.t_s.size for r in revs] == [40, 1 + 19 + 21 + 21, 1 + 20, 1 + 10]
    # Reported frequency: from the ring start that closes the revolution.
    assert math.isnan(revs[0].reported_freq_hz) and math.isnan(revs[0].measured_freq_hz)
    assert math.isnan(revs[1].reported_freq_hz)  # closed by ring(150) without CT bits
    assert revs[2].reported_freq_hz == 7.0
    # Measured frequency: 1 / time between its ring starts = 3000 / ordinary samples.
    assert revs[1].measured_freq_hz == pytest.approx(SAMPLE_RATE_HZ / 61)
    assert revs[2].measured_freq_hz == pytest.approx(SAMPLE_RATE_HZ / 20)
    assert revs[1].freq_hz == revs[1].measured_freq_hz and revs[2].freq_hz == 7.0
    assert math.isnan(revs[3].reported_freq_hz) and math.isnan(revs[3].measured_freq_hz)
    assert revs[1].t_start_s == pytest.approx(40 / SAMPLE_RATE_HZ)
    assert revs[1].angle_deg[0] == 340.0 and revs[1].distance_mm[0] == 0.0
    whole, _ = decode_bytes(stream)
    assert np.array_equal(np.concatenate([r.angle_deg for r in revs]), whole.angle_deg)


def test_revolutions_from_a_ring_start_have_no_leading_partial() -> None:
    revs = _revolutions([ring(0.0) + ordinary(1.0, 5.0, [4000] * 5) + ring(6.0)])
    assert [(r.index, r.complete) for r in revs] == [(0, True), (1, False)]
    assert revs[1].t_s.size == 1


def test_revolutions_do_not_depend_on_chunking() -> None:
    stream = vector_bytes("multi_revolution")
    whole = _revolutions([stream])
    pieces = _revolutions([stream[i : i + 5] for i in range(0, len(stream), 5)])
    assert len(whole) == len(pieces) == 5  # leading partial + 4 ring starts
    for a, b in zip(whole, pieces, strict=True):
        assert (a.index, a.complete, a.t_start_s) == (b.index, b.complete, b.t_start_s)
        assert np.array_equal(a.angle_deg, b.angle_deg) and np.array_equal(a.t_s, b.t_s)
        assert np.array_equal(
            [a.reported_freq_hz, a.measured_freq_hz],
            [b.reported_freq_hz, b.measured_freq_hz],
            equal_nan=True,
        )
    # Rings 6.0 Hz, none, 6.1 Hz, none: only revolution 2 is closed by a reporting ring
    # (the leading partial's closing ring is not its own frequency).
    reported = [r.reported_freq_hz for r in whole]
    assert np.array_equal(reported, [np.nan, np.nan, 6.1, np.nan, np.nan], equal_nan=True)


def test_a_pause_closes_the_open_revolution() -> None:
    """A stream that pauses for longer than MAX_SAMPLE_GAP_S mid-revolution (a node that
    rebooted, a cable out and back) closes the open revolution at the pause: no revolution
    joins samples from both sides, and the next complete one starts at the next ring start."""
    five = [4000] * 5
    records = [
        (0, ring(0.0) + ordinary(1.0, 5.0, five)),
        (10_000, ordinary(6.0, 10.0, five)),
        (3_010_000, ordinary(200.0, 204.0, five)),  # 3 s later (placed on, until confirmed)
        (3_020_000, ring(0.0) + ordinary(1.0, 5.0, five)),
        (3_030_000, ring(6.0) + ordinary(7.0, 11.0, five)),
    ]
    for pieces in (1, 3):  # the same however the records are cut
        dec = StreamDecoder()
        asm = RevolutionAssembler(min_samples=1)
        revs = []
        for t, d in records:
            step = -(-len(d) // pieces)
            for j in range(0, len(d), step):
                revs += asm.push(dec.feed(d[j : j + step], t if j == 0 else None))
        assert dec.stats.time_gaps == 1
        revs += asm.push(dec.finish()) + asm.finish()
        assert [(r.index, r.complete, r.t_s.size) for r in revs] == [
            (0, False, 16),
            (1, True, 6),
            (2, False, 6),
        ]  # fmt: skip (before the pause closed it, revolution 0 was "complete", 3 s long)
        assert revs[0].t_s[-1] < 0.1 and revs[1].t_s[0] > 3.0
        assert all(np.diff(r.t_s).max(initial=0) <= MAX_SAMPLE_GAP_S for r in revs)


# --------------------------------------------------------------------------- properties

words16 = st.integers(0, 0xFFFF)
angle_field = st.integers(0, 0x7FFF).map(lambda u: (u << 1) | 1)


@st.composite
def valid_packets(draw: st.DrawFn) -> tuple[int, int, int, list[int]]:
    """(ct, fsa_raw, lsa_raw, words) of an arbitrary valid packet."""
    if draw(st.booleans()):  # ring-start shaped
        raw = draw(angle_field)
        return (draw(st.integers(0, 127)) << 1) | 1, raw, raw, [draw(words16)]
    lsn = draw(st.integers(1, MAX_LSN))
    ct = draw(st.integers(0, 0xFF))
    return (
        ct,
        draw(angle_field),
        draw(angle_field),
        draw(st.lists(words16, min_size=lsn, max_size=lsn)),
    )


POWER_ON = bytes.fromhex("a55a0500004081")
INFO = bytes.fromhex("a55a1400000004") + bytes(range(20))


@st.composite
def pieces(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["valid", "valid", "corrupt", "cut", "info", "garbage", "hdr"]))
    if kind == "info":
        return draw(st.sampled_from([POWER_ON, INFO, INFO[:9], b"\xa5", b"\x5a"]))
    if kind == "garbage":
        return draw(st.binary(max_size=24))
    if kind == "hdr":
        return draw(st.sampled_from([b"\xaa", b"\xaa\x55", b"\xaa\xaa\x55", b"\xaa\x55\x00"]))
    pkt = encode_packet(*draw(valid_packets()))
    if kind == "corrupt":
        i = draw(st.integers(2, len(pkt) - 1))
        return pkt[:i] + bytes([pkt[i] ^ draw(st.integers(1, 255))]) + pkt[i + 1 :]
    if kind == "cut":
        return pkt[: draw(st.integers(1, len(pkt) - 1))]
    return pkt


streams = st.lists(pieces(), max_size=12).map(b"".join)
cut_lists = st.lists(st.integers(0, 10_000), max_size=16)


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    pts = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(pts)]


def decode_chunks(
    chunks: list[bytes], times: list[int | None] | None = None
) -> tuple[PacketBatch, DecodeStats]:
    dec = StreamDecoder()
    ts = times if times is not None else [None] * len(chunks)
    parts = [dec.feed(c, t) for c, t in zip(chunks, ts, strict=True)]
    parts.append(dec.finish())
    assert dec.pending_bytes == 0
    return PacketBatch.concat(parts), dec.stats


PROPS = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPS
@given(valid_packets())
def test_encode_decode_round_trip(fields: tuple[int, int, int, list[int]]) -> None:
    ct, fsa_raw, lsa_raw, words = fields
    data = encode_packet(ct, fsa_raw, lsa_raw, words)
    assert len(data) == 10 + 2 * len(words)
    p = decode_packet(data)
    ring_start = bool(ct & 1)
    assert (p.ct, p.lsn, p.ring_start) == (ct, len(words), ring_start)
    assert p.freq_hz == ((ct >> 1) / 10.0 if ring_start and ct >> 1 else None)
    assert p.fsa_deg == (fsa_raw >> 1) / 64 and p.lsa_deg == (lsa_raw >> 1) / 64
    assert p.checksum == int.from_bytes(data[8:10], "little")
    d = np.array(words) / 4.0
    assert np.array_equal(p.distance_mm, d)
    # Angles written out independently (note sections 1.7-1.8).
    diff = p.lsa_deg - p.fsa_deg + (360.0 if p.lsa_deg < p.fsa_deg else 0.0)
    for i, (a, di) in enumerate(zip(p.angle_deg, d, strict=True)):
        base = p.fsa_deg + (diff * i / (len(words) - 1) if len(words) > 1 else 0.0)
        corr = math.degrees(math.atan(21.8 * (155.3 - di) / (155.3 * di))) if di > 0 else 0.0
        assert 0.0 <= a < 360.0
        assert float(wrapped_diff(a, base + corr)) < 1e-9
    batch, stats = decode_bytes(data)
    assert batch.n_packets == 1 and stats.bytes_skipped == 0
    assert np.array_equal(batch.angle_deg, p.angle_deg)


@PROPS
@given(streams, cut_lists)
def test_chunking_does_not_change_anything(data: bytes, cuts: list[int]) -> None:
    whole, whole_stats = decode_bytes(data)
    batch, stats = decode_chunks(split(data, cuts))
    assert_same_batches(batch, whole)
    assert stats == whole_stats


@PROPS
@given(streams, cut_lists, cut_lists, st.lists(st.integers(0, 2**40), min_size=17, max_size=17))
def test_chunking_with_records_does_not_change_anything(
    data: bytes, record_cuts: list[int], sub_cuts: list[int], stamps: list[int]
) -> None:
    records = split(data, record_cuts)
    times: list[int | None] = list(stamps[: len(records)])
    ref, ref_stats = decode_chunks(records, times)
    # Each record cut further; its first piece carries the timestamp.
    chunks: list[bytes] = []
    chunk_times: list[int | None] = []
    for rec, t in zip(records, times, strict=True):
        sub = split(rec, sub_cuts) if rec else [rec]
        chunks += sub
        chunk_times += [t] + [None] * (len(sub) - 1)
    batch, stats = decode_chunks(chunks, chunk_times)
    assert_same_batches(batch, ref)
    assert stats == ref_stats
    # feed_many over all records at once.
    dec = StreamDecoder()
    many = PacketBatch.concat([dec.feed_many(zip(records, times, strict=True)), dec.finish()])
    assert_same_batches(many, ref)
    assert dec.stats == ref_stats


@PROPS
@given(streams)
def test_decoder_agrees_with_the_reference_decoder(data: bytes) -> None:
    batch, stats = decode_bytes(data)
    ref = GEN.reference_decode(data)
    expect = {
        "packets": ref.packets,
        "samples": [[a, d] for a, d in ref.samples],
        "counters": ref.counters,
    }
    assert_matches(batch, stats, data, expect)


@PROPS
@given(st.binary(max_size=3000), cut_lists)
def test_arbitrary_bytes_never_raise(data: bytes, cuts: list[int]) -> None:
    batch, stats = decode_chunks(split(data, cuts))
    assert stats.bytes_in == len(data)
    assert np.all((batch.angle_deg >= 0.0) & (batch.angle_deg < 360.0))
    assert np.all(np.diff(batch.offset) >= 10)


no_aa = st.binary(max_size=40).map(lambda b: b.replace(b"\xaa", b""))


@PROPS
@given(st.lists(st.tuples(no_aa, valid_packets()), min_size=1, max_size=8), no_aa, cut_lists)
def test_every_packet_between_garbage_without_aa_is_found(
    parts: list[tuple[bytes, tuple[int, int, int, list[int]]]], tail: bytes, cuts: list[int]
) -> None:
    data = b""
    offsets = []
    words: list[int] = []
    for garbage, fields in parts:
        data += garbage
        offsets.append(len(data))
        data += encode_packet(*fields)
        words += fields[3]
    data += tail
    batch, stats = decode_chunks(split(data, cuts))
    assert batch.offset.tolist() == offsets
    assert np.array_equal(batch.distance_mm, np.array(words) / 4.0)
    assert stats.bytes_skipped == sum(len(g) for g, _ in parts) + len(tail)
    assert stats.rejected_packets == 0 and stats.truncated_packets == 0


@PROPS
@given(streams, cut_lists)
def test_counters_add_up(data: bytes, cuts: list[int]) -> None:
    dec = StreamDecoder()
    accepted = samples = zeros = packets = rings = 0
    for chunk in [*split(data, cuts), None]:
        b = dec.feed(chunk) if chunk is not None else dec.finish()
        accepted += int(np.sum(10 + 2 * b.lsn))
        samples += b.n_samples
        zeros += int(np.count_nonzero(b.distance_mm == 0))
        packets += b.n_packets
        rings += int(np.count_nonzero(b.ring_start))
        s = dec.stats
        assert s.bytes_in == s.bytes_skipped + accepted + dec.pending_bytes
        assert dec.pending_bytes < 10 + 2 * MAX_LSN
    s = dec.stats
    assert dec.pending_bytes == 0
    assert s.bytes_in == len(data) == s.bytes_skipped + accepted
    assert (s.packets, s.ring_starts, s.samples) == (packets, rings, samples)
    assert s.valid_samples == samples - zeros


def test_large_stream_matches_reference_and_any_chunking() -> None:
    """~200 KB of mixed traffic: several 64 KiB decoding blocks, both A5 5A search paths."""
    rng = np.random.default_rng(7)
    parts: list[bytes] = []
    for _ in range(6000):
        kind = rng.integers(0, 10)
        lsn = int(rng.integers(1, MAX_LSN + 1))
        words = rng.integers(0, 65536, lsn).tolist()
        pkt = encode_packet(
            int(rng.integers(0, 256)),
            angle_to_raw(rng.uniform(0, 360)),
            angle_to_raw(rng.uniform(0, 360)),
            words,
        )
        if kind == 0:
            parts.append(rng.integers(0, 256, int(rng.integers(1, 40)), np.uint8).tobytes())
        elif kind == 1:
            parts.append(POWER_ON if rng.random() < 0.5 else INFO)
        elif kind == 2:
            i = int(rng.integers(2, len(pkt)))
            parts.append(pkt[:i] + bytes([pkt[i] ^ 0x10]) + pkt[i + 1 :])
        elif kind == 3:
            parts.append(pkt[: int(rng.integers(1, len(pkt)))])
        else:
            parts.append(pkt)
    data = b"".join(parts) + V3[:15]  # ends inside a packet
    assert len(data) > 3 * 65536
    whole, stats = decode_bytes(data)
    ref = GEN.reference_decode(data)
    expect = {"packets": ref.packets, "samples": ref.samples, "counters": ref.counters}
    assert_matches(whole, stats, data, expect)
    assert stats.info_frames > 0 and stats.truncated_packets == 1
    assert min(stats.checksum_errors, stats.lsn_errors, stats.checkbit_errors) > 0
    for size in (1000, 4097, 70000):
        batch, st2 = decode_chunks([data[i : i + size] for i in range(0, len(data), size)])
        assert_same_batches(batch, whole)
        assert st2 == stats


# --------------------------------------------------------------------------- bounded revolutions


def _assembled(
    chunks: list[bytes], min_samples: int = MIN_REVOLUTION_SAMPLES, max_samples: int = 3000
) -> tuple[list[Revolution], RevolutionAssembler]:
    dec = StreamDecoder()
    asm = RevolutionAssembler(stats=dec.stats, min_samples=min_samples, max_samples=max_samples)
    out: list[Revolution] = []
    for c in chunks:
        out += asm.push(dec.feed(c))
    out += asm.push(dec.finish())
    out += asm.finish()
    return out, asm


def test_a_ring_start_flood_is_one_revolution_and_counted() -> None:
    revs, asm = _assembled([ring(0.0) * 5000 + ordinary(1.0, 5.0, [4000] * 5)])
    assert len(revs) == 1
    assert asm.stats.short_revolutions == 4999
    assert asm.stats.ring_starts == 5000


def test_a_revolution_without_ring_starts_is_cut_at_the_maximum() -> None:
    pkt = ordinary(1.0, 20.0, [4000] * 40)
    revs, asm = _assembled([pkt * 200])  # 8000 samples, no ring start
    assert [r.t_s.size for r in revs] == [3000, 3000, 2000]
    assert not any(r.complete for r in revs)
    assert asm.stats.split_revolutions == 2


packet_kinds = st.lists(st.sampled_from(["ring", "p5", "p40"]), max_size=120)


@PROPS
@given(packet_kinds, cut_lists, st.integers(1, 60), st.integers(20, 400))
def test_bounded_revolutions_do_not_depend_on_chunking(
    kinds: list[str], cuts: list[int], min_samples: int, max_samples: int
) -> None:
    parts = {"ring": ring(10.0), "p5": ordinary(1.0, 5.0, [4000] * 5),
             "p40": ordinary(1.0, 40.0, [4000] * 40)}  # fmt: skip
    data = b"".join(parts[k] for k in kinds)
    whole, a = _assembled([data], min_samples, max_samples)
    pieces, b = _assembled(split(data, cuts), min_samples, max_samples)
    assert [(r.index, r.complete, r.t_s.tobytes()) for r in whole] == [
        (r.index, r.complete, r.t_s.tobytes()) for r in pieces
    ]
    assert a.stats == b.stats
    # Every sample is in exactly one revolution, and none exceeds the bound by a packet.
    assert sum(r.t_s.size for r in whole) == a.stats.samples
    assert all(r.t_s.size <= max_samples + 40 + kinds.count("ring") for r in whole)


def test_require_packets_names_the_source() -> None:
    _, stats = decode_bytes(b"\x00" * 50)
    with pytest.raises(NoPacketsError, match=r"no X2 packets found in x\.bin \(50 bytes skipped\)"):
        require_packets(stats, "x.bin")
    _, ok = decode_bytes(ring(0.0))
    require_packets(ok, "y.bin")
