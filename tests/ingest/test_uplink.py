"""The node-side reference encoder: the X2 framer and the frames it builds."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips import protocol
from lidar_ips.core.x2 import decode_bytes, encode_packet, ring_start_packet
from lidar_ips.ingest.uplink import NodeUplink, UplinkConfig, X2Framer
from lidar_ips.protocol import DataFrame, StatusFrame, check_payload, decode_node_message

GOOD = encode_packet(0, 65, 641, [4000 + i for i in range(12)])


def _stream(seed: int) -> bytes:
    """Packets with garbage, a corrupt packet and an A5 5A info frame between them."""
    rng = np.random.default_rng(seed)
    out = [b"\xa5\x5a\x14\x00\x00\x00\x04", b"\x00\xaa"]
    for i in range(60):
        lsn = int(rng.integers(1, 41))
        pkt = bytearray(encode_packet(0, 2 * i + 1, 2 * i + 81, rng.integers(0, 30000, lsn)))
        if i % 17 == 5:
            pkt[-1] ^= 0x10  # checksum mismatch
        out.append(bytes(pkt))
        if i % 11 == 3:
            out.append(bytes(rng.integers(0, 256, 7, dtype=np.uint8)))
        if i % 20 == 0:
            out.append(ring_start_packet(10.0, 6.0))
    return b"".join(out)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 50), cuts=st.lists(st.integers(1, 300), min_size=1, max_size=6))
def test_the_framer_finds_the_decoders_packets_however_the_stream_is_cut(
    seed: int, cuts: list[int]
) -> None:
    stream = _stream(seed)
    framer = X2Framer()
    got = []
    at, i = 0, 0
    while at < len(stream):
        n = cuts[i % len(cuts)]
        got += framer.feed(stream[at : at + n])
        at, i = at + n, i + 1
    want, stats = decode_bytes(stream)
    assert [p.offset for p in got] == want.offset.tolist()
    assert b"".join(p.data for p in got) == b"".join(
        stream[o : o + 10 + 2 * n] for o, n in zip(want.offset, want.lsn, strict=True)
    )
    assert framer.dropped_packets >= stats.checksum_errors >= 1


def test_frames_hold_whole_packets_within_the_limit_and_carry_the_counters() -> None:
    node = NodeUplink(7, UplinkConfig(max_frame_bytes=200, flush_after_us=10**9))
    broken = bytearray(GOOD)
    broken[-1] ^= 1
    node.note_uart_errors(3, overruns=1)
    node.feed_samples(GOOD * 3 + bytes(broken) + GOOD * 6, 5_000_000, 6_000_000)
    node.poll(6_000_000 + 10**9)
    frames = [decode_node_message(bytes(s.data)) for s in node.ring]
    assert all(isinstance(f, DataFrame) for f in frames)
    data = [f for f in frames if isinstance(f, DataFrame)]
    # 34-byte packets, 172 payload bytes a frame: 5 fit
    assert [(f.seq, f.packet_count) for f in data] == [(0, 5), (1, 4)]
    for f in data:
        assert len(f.encode()) <= 200
        check_payload(f.payload, f.packet_count)
    counts = [f.packet_count or 0 for f in data]  # offline, never welcomed: DATA, with counts
    assert sum(counts) == 9
    assert sum(f.dropped_packets for f in data) == 1 and data[0].uart_errors == 3
    # sample counting from the anchor: 12 samples a packet at 3000 Hz
    assert data[1].node_clock_us == 5_000_000 + round(counts[0] * 12 * 1e6 / 3000)
    status = decode_node_message(node.status(9_000_000, "x2node test"))
    assert isinstance(status, StatusFrame)
    assert (status.dropped_packets, status.uart_errors, status.uart_overruns) == (1, 3, 1)
    assert status.ring_frames == 2 and status.uptime_s == 9


def test_received_bytes_are_stamped_by_the_clock_rule() -> None:
    node = NodeUplink(7, UplinkConfig(flush_after_us=0))
    ring = ring_start_packet(0.0, 6.0)
    node.feed_received(ring + GOOD, rx_end_us=1_000_000)
    (slot,) = node.ring
    f = decode_node_message(bytes(slot.data))
    assert isinstance(f, DataFrame)
    # the ring start's first byte came len(ring + GOOD) bytes before the end; it takes no
    # sample slot
    assert f.node_clock_us == 1_000_000 - (len(ring) + len(GOOD)) * protocol.X2_BYTE_US


def test_the_full_ring_drops_its_oldest_and_counts_them() -> None:
    node = NodeUplink(7, UplinkConfig(flush_after_us=0, ring_bytes=3 * (28 + len(GOOD))))
    for i in range(5):
        node.feed_samples(GOOD, None, 1000 * i)
    assert [s.seq for s in node.ring] == [2, 3, 4]
    assert node.counters.ring_dropped_frames == 2
    hello = decode_node_message(node.connect())
    assert isinstance(hello, protocol.Hello)
    assert (hello.oldest_seq, hello.next_seq) == (2, 5)


def test_flush_closes_the_open_frame_and_says_when_poll_would() -> None:
    up = NodeUplink(7, UplinkConfig(flush_after_us=15_000))
    assert up.flush_due_us() is None and up.flush() == []
    up.feed_samples(_stream(3)[:300], 0, now_us=1_000)
    assert up.flush_due_us() == 16_000  # the open frame's first packet + flush_after_us
    assert up.poll(15_999) == [] and up.counters.frames == 0
    up.flush()  # offline: the frame goes into the ring, nothing to send yet
    assert up.counters.frames == 1 and len(up.ring) == 1 and up.flush_due_us() is None


def test_status_takes_the_uptime_of_a_host_client() -> None:
    up = NodeUplink(7)
    default = decode_node_message(up.status(90_000_000, "v"))
    assert isinstance(default, StatusFrame) and default.uptime_s == 90
    own = decode_node_message(up.status(90_000_000, "v", uptime_s=4))
    assert isinstance(own, StatusFrame) and own.uptime_s == 4


def _welcome(node: NodeUplink, minor: int) -> list[bytes]:
    node.connect()
    w = protocol.Welcome(node.boot_id, node.oldest_seq, minor=minor).encode()
    return node.on_message(w, 0)


def _frame(node: NodeUplink, data: bytes, t_us: int) -> list[bytes]:
    """``data`` as one frame of its own (fed, then the flush timer)."""
    return node.feed_samples(data, t_us, t_us) + node.poll(t_us + 1)


def test_frames_are_compact_after_a_1_1_welcome_and_dropped_for_a_1_0_gateway() -> None:
    node = NodeUplink(9, UplinkConfig(flush_after_us=1))
    assert _frame(node, GOOD, 1_000_000) == []  # offline: ringed, not sent
    assert node.ring[0].data[4] == protocol.MessageType.DATA  # before any WELCOME: DATA
    resent = _welcome(node, 1)
    assert [r[4] for r in resent] == [protocol.MessageType.DATA]  # ringed as it was made
    (sent,) = _frame(node, GOOD, 1_100_000)
    frame = decode_node_message(sent)
    assert sent[4] == protocol.MessageType.DATA_COMPACT and len(sent) == 20 + len(GOOD)
    assert isinstance(frame, DataFrame) and frame.compact and frame.payload == GOOD
    assert frame.node_clock_us == 1_100_000
    # Offline again, more compact frames; then a 1.0 gateway: it could not read them, so
    # they are dropped and counted, and the node makes DATA frames again.
    node.disconnect()
    _frame(node, GOOD, 1_200_000)
    _frame(node, GOOD, 1_300_000)
    t = protocol.MessageType
    # (no ACK came: the first frame, a DATA, is still in the ring too)
    assert [s.data[4] for s in node.ring] == [
        t.DATA,
        t.DATA_COMPACT,
        t.DATA_COMPACT,
        t.DATA_COMPACT,
    ]
    before = node.counters.ring_dropped_frames
    assert [r[4] for r in _welcome(node, 0)] == [t.DATA]  # resent; the compact ones gone
    assert node.counters.ring_dropped_frames == before + 3 and len(node.ring) == 1
    (sent,) = _frame(node, GOOD, 1_400_000)
    assert sent[4] == protocol.MessageType.DATA and len(sent) == 28 + len(GOOD)
