"""The gateway's link state machine, alone and against the node-side reference encoder over
in-memory channels that break, lose, duplicate and reorder."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips import protocol
from lidar_ips.core.x2 import PacketBatch, decode_bytes, encode_packet, ring_start_packet
from lidar_ips.ingest.link import GatewayLink, LinkConfig
from lidar_ips.ingest.uplink import NodeUplink, UplinkConfig
from lidar_ips.protocol import (
    Ack,
    CloseCode,
    DataFrame,
    ErrorMessage,
    Hello,
    StatusFrame,
    Welcome,
    decode_gateway_message,
)

EPOCH_S = 1.7e9
BOOT = 0x5EED0001


def x2_stream(seed: int, packets: int) -> bytes:
    """A clean X2 stream: a ring start every 40 packets, LSN 1..40 (seeded)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(packets):
        if i % 40 == 0:
            out.append(ring_start_packet(float(i % 360), 6.0))
        lsn = int(rng.integers(1, 41))
        fsa = int(rng.integers(0, 360 * 64))
        lsa = (fsa + 300) % (360 * 64)
        out.append(encode_packet(0, fsa << 1 | 1, lsa << 1 | 1, rng.integers(0, 32000, lsn)))
    return b"".join(out)


def frame(seq: int, clock_us: int = 1000, packets: int = 1) -> bytes:
    payload = encode_packet(0, 65, 641, [4000] * 8) * packets
    return DataFrame(seq, clock_us + 10_000 * seq, packets, payload).encode()


def hello(
    link: GatewayLink, now: float, oldest: int = 0, nxt: int = 0, boot: int = BOOT
) -> Welcome:
    ev = link.receive(Hello(boot, oldest, nxt).encode(), now)
    assert ev.close is None and not ev.bad
    (w,) = ev.replies
    assert isinstance(w, Welcome)
    return w


def all_packets(link: GatewayLink) -> PacketBatch:
    return PacketBatch.concat([d.batch for d in link.take_packets()])


# --------------------------------------------------------------------------- gateway alone


def test_in_order_frames_are_delivered_and_acked_every_n_frames() -> None:
    link = GatewayLink("n1", LinkConfig(ack_every_frames=4))
    link.connected(EPOCH_S)
    assert hello(link, EPOCH_S).resume_seq == 0
    acks = []
    for seq in range(10):
        ev = link.receive(frame(seq), EPOCH_S + 0.01 * seq)
        assert [d.frame.seq for d in ev.deliveries] == [seq]
        acks += [r for r in ev.replies if isinstance(r, Ack)]
    assert [a.next_seq for a in acks] == [4, 8]
    assert link.counters.frames == 10 and link.counters.packets == 10
    # the time-based ack takes the rest
    assert not link.poll(EPOCH_S + 0.1).replies
    (late,) = link.poll(EPOCH_S + 0.09 + 0.25).replies
    assert isinstance(late, Ack) and late.next_seq == 10
    batch = all_packets(link)
    assert batch.n_packets == 10 and link.counters.corrupt_packets == 0


def test_duplicates_and_gaps_are_counted_with_their_range() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    for seq in (0, 1, 1, 0, 5, 6, 3, 7):
        link.receive(frame(seq), EPOCH_S + 0.01 * seq)
    c = link.counters
    assert (c.frames, c.duplicates, c.late_frames, c.gaps, c.frames_lost) == (5, 2, 1, 1, 3)
    (gap,) = link.gaps
    assert (gap.boot_id, gap.first_seq, gap.last_seq, gap.frames) == (BOOT, 2, 4, 3)
    assert link.next_seq == 8


def test_hello_resumes_where_the_gateway_is_and_counts_what_the_ring_dropped() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    for seq in range(3):
        link.receive(frame(seq), EPOCH_S)
    link.disconnected()
    link.connected(EPOCH_S + 5)
    # the node still holds 1..9: the gateway has up to 2, so it resumes at 3
    assert hello(link, EPOCH_S + 5, oldest=1, nxt=10).resume_seq == 3
    link.disconnected()
    link.connected(EPOCH_S + 9)
    # now the node's ring lost 3..5 during an outage
    assert hello(link, EPOCH_S + 9, oldest=6, nxt=12).resume_seq == 6
    assert link.counters.frames_lost == 3 and link.gaps[-1].first_seq == 3


def test_a_new_boot_is_a_new_stream_and_the_state_resumes_a_restarted_gateway() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    for seq in range(4):
        link.receive(frame(seq), EPOCH_S)
    assert hello(link, EPOCH_S + 1, boot=BOOT + 1).resume_seq == 0
    assert link.counters.streams == 2 and link.counters.frames_lost == 0
    ev = link.receive(frame(0), EPOCH_S + 1)
    assert len(ev.deliveries) == 1 and ev.deliveries[0].boot_id == BOOT + 1
    decoded = link.take_packets()
    assert [d.boot_id for d in decoded] == [BOOT, BOOT + 1]
    assert [d.batch.n_packets for d in decoded] == [4, 1]
    # a restarted gateway with the checkpoint asks only for what it lacks
    again = GatewayLink("n1", state=link.to_state())
    again.connected(EPOCH_S + 2)
    assert hello(again, EPOCH_S + 2, boot=BOOT + 1, oldest=0, nxt=5).resume_seq == 1


def test_a_node_whose_story_contradicts_the_gateway_starts_a_new_stream() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    for seq in range(5):
        link.receive(frame(seq), EPOCH_S)
    # same boot id, but the node says it has made only 2 frames
    assert hello(link, EPOCH_S + 1, oldest=0, nxt=2).resume_seq == 0
    assert link.counters.streams == 2


def test_bad_frames_are_counted_described_and_answered_but_never_stop_the_link() -> None:
    link = GatewayLink("cart-7", LinkConfig(report_interval_s=10.0))
    link.connected(EPOCH_S)
    ev = link.receive(frame(0), EPOCH_S)  # before HELLO
    assert not ev.deliveries and ev.bad[0].error.code == protocol.ErrorCode.OUT_OF_SEQUENCE
    hello(link, EPOCH_S)
    good = frame(0)
    bad_magic = b"XX" + good[2:]
    ev = link.receive(bad_magic, EPOCH_S + 11)
    (bad,) = ev.bad
    text = bad.describe()
    # no magic, so no trustworthy sequence number; the first bytes tell what came
    assert "cart-7" in text and "seq ?" in text and "58 58 01 01" in text
    assert "FrameMagicError" in text and bad.report
    (err,) = ev.replies
    assert isinstance(err, ErrorMessage) and err.code == protocol.ErrorCode.BAD_MAGIC
    assert err.seq == protocol.NO_SEQ
    # a second one within the interval is counted, not answered
    ev = link.receive(good[:-3], EPOCH_S + 12)
    assert ev.bad and not ev.bad[0].report and not ev.replies
    assert ev.bad[0].seq == 0 and "seq 0" in ev.bad[0].describe()
    ev = link.receive(b"\x00" * 9000, EPOCH_S + 13)
    assert ev.bad[0].seq is None
    assert link.receive(good, EPOCH_S + 14).deliveries  # the link goes on
    c = link.counters
    assert c.bad_frames == 4 and c.reports_suppressed == 2
    assert c.bad_by_kind == {
        "FrameSequenceError": 1,
        "FrameMagicError": 1,
        "FrameTruncatedError": 1,
        "FrameTooLargeError": 1,
    }


def test_corrupt_packets_inside_a_frame_are_counted_and_the_good_ones_kept() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    good = encode_packet(0, 65, 641, [4000] * 8)
    broken = bytearray(good)
    broken[12] ^= 0xFF  # a sample byte: checksum mismatch
    payload = good + bytes(broken) + good
    ev = link.receive(DataFrame(0, 5000, 3, payload).encode(), EPOCH_S)
    assert ev.deliveries and not ev.bad  # the chain of packets is whole
    assert all_packets(link).n_packets == 2
    assert link.counters.corrupt_packets == 1
    # a payload that breaks the chain is described but still delivered
    ev = link.receive(DataFrame(1, 6000, 2, good + good[:12]).encode(), EPOCH_S)
    assert ev.deliveries and ev.bad and link.counters.payload_errors == 1
    assert link.counters.bad_frames == 0


def test_a_major_version_mismatch_closes_with_its_code() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    raw = bytearray(Hello(BOOT, 0, 0).encode())
    raw[2] = 2
    ev = link.receive(bytes(raw), EPOCH_S)
    assert ev.close is not None and ev.close.code == CloseCode.VERSION_MISMATCH
    assert int(ev.close.code) == 4426


def test_no_hello_in_time_closes_with_4400() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    assert link.poll(EPOCH_S + 4.9).close is None
    close = link.poll(EPOCH_S + 5.0).close
    assert close is not None and close.code == CloseCode.BAD_HELLO


def test_status_frames_are_kept() -> None:
    link = GatewayLink("n1")
    s = StatusFrame(10, 1, 2, 3, 4, 5, 6, 7, 8, 9, 600, 500, -70, 1, "x2node 0.1")
    ev = link.receive(s.encode(), EPOCH_S)
    assert ev.status == s == link.last_status and link.counters.status_frames == 1


def test_frames_are_stamped_with_gateway_time_through_the_node_clock() -> None:
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    hello(link, EPOCH_S)
    offset = EPOCH_S + 3.0  # gateway time of node-clock 0
    for seq in range(50):
        node_us = 2_000_000 + seq * 20_000
        arrival = offset + node_us * 1e-6 + 0.002 + (0.03 if seq % 7 == 0 else 0.0)
        ev = link.receive(DataFrame(seq, node_us, 1, frame(0)[28:]).encode(), arrival)
    d = ev.deliveries[0]
    # the lower envelope: the 2 ms floor, not the 30 ms late frames
    assert d.gateway_time_s - (offset + d.frame.node_clock_us * 1e-6) == pytest.approx(
        0.002, abs=1e-6
    )
    (decoded,) = link.take_packets()
    assert decoded.clock is not None
    t0 = decoded.clock.to_gateway(float(decoded.batch.t_s[0]))
    assert t0 == pytest.approx(offset + 2.002, abs=1e-6)


# --------------------------------------------------------------------------- both sides


@dataclass
class Wire:
    """Both sides of one node's link with the messages in flight between them."""

    node: NodeUplink
    gw: GatewayLink
    up: list[bytes] = field(default_factory=list)
    down: list[bytes] = field(default_factory=list)
    online: bool = False
    now_us: int = 1_000_000
    delivered: list[tuple[int, int]] = field(default_factory=list)  # (boot, seq)
    payloads: dict[int, bytes] = field(default_factory=dict)  # seq -> delivered payload

    @property
    def now_s(self) -> float:
        return EPOCH_S + self.now_us * 1e-6 + 0.003

    def connect(self) -> None:
        if not self.online:
            self.online = True
            self.gw.connected(self.now_s)
            self.up.append(self.node.connect())

    def cut(self) -> None:
        """The connection breaks: whatever is in flight is gone."""
        self.online = False
        self.up.clear()
        self.down.clear()
        self.node.disconnect()
        self.gw.disconnected()

    def send(self, messages: list[bytes]) -> None:
        if self.online:
            self.up.extend(messages)

    def deliver_up(self, k: int, index: int = 0) -> None:
        for _ in range(min(k, len(self.up) - index)):
            ev = self.gw.receive(self.up.pop(index), self.now_s)
            self.delivered += [(d.boot_id, d.frame.seq) for d in ev.deliveries]
            self.payloads.update((d.frame.seq, d.frame.payload) for d in ev.deliveries)
            self.down += [r.encode() for r in ev.replies]
            assert ev.close is None

    def deliver_down(self, k: int) -> None:
        for _ in range(min(k, len(self.down))):
            self.send(self.node.on_message(self.down.pop(0), self.now_us))

    def tick(self, dt_us: int) -> None:
        self.now_us += dt_us
        self.send(self.node.poll(self.now_us))
        self.down += [r.encode() for r in self.gw.poll(self.now_s).replies]

    def settle(self) -> None:
        """A clean connection at the end: everything still in the node's ring arrives."""
        self.tick(1_000_000)
        self.cut()
        self.connect()
        for _ in range(1000):
            if not self.up and not self.down:
                break
            self.deliver_up(len(self.up))
            self.deliver_down(len(self.down))
        self.tick(1_000_000)
        self.deliver_up(len(self.up))
        self.deliver_down(len(self.down))


def chunks_of(stream: bytes, sizes: list[int]) -> list[bytes]:
    out, at, i = [], 0, 0
    while at < len(stream):
        n = sizes[i % len(sizes)]
        out.append(stream[at : at + n])
        at += n
        i += 1
    return out


OPS = st.lists(
    st.tuples(
        st.sampled_from(["feed", "feed", "feed", "up", "down", "cut", "connect", "tick"]),
        st.integers(1, 12),
    ),
    max_size=150,
)


def _run(
    ops: list[tuple[str, int]], stream: bytes, sizes: list[int], ring_bytes: int
) -> tuple[Wire, list[bytes]]:
    node = NodeUplink(BOOT, UplinkConfig(ring_bytes=ring_bytes, max_frame_bytes=600))
    w = Wire(node, GatewayLink("n1", LinkConfig(ack_every_frames=3)))
    chunks = chunks_of(stream, sizes)
    fed = 0

    def feed() -> None:
        nonlocal fed
        chunk = chunks[fed]
        w.now_us += len(chunk) * protocol.X2_BYTE_US
        w.send(node.feed_samples(chunk, 1_000_000 if fed == 0 else None, w.now_us))
        fed += 1

    for op, k in ops:
        if op == "feed" and fed < len(chunks):
            for _ in range(min(k, len(chunks) - fed)):
                feed()
        elif op == "up":
            w.deliver_up(k)
        elif op == "down":
            w.deliver_down(k)
        elif op == "cut":
            w.cut()
        elif op == "connect":
            w.connect()
        elif op == "tick":
            w.tick(k * 5000)
    while fed < len(chunks):
        feed()
    w.settle()
    return w, chunks


@settings(max_examples=60, deadline=None)
@given(ops=OPS, sizes=st.lists(st.integers(1, 400), min_size=1, max_size=5))
def test_over_a_breaking_connection_nothing_is_lost_or_duplicated(
    ops: list[tuple[str, int]], sizes: list[int]
) -> None:
    """A TCP-like channel (in order, cut at any point, both directions): with a ring big
    enough, every frame arrives exactly once, in order, and the gateway decodes exactly the
    packets and sample times of the original X2 stream."""
    stream = x2_stream(7, 120)
    w, _ = _run(ops, stream, sizes, ring_bytes=1 << 20)
    node, gw = w.node, w.gw
    assert node.counters.ring_dropped_frames == 0
    assert w.delivered == [(BOOT, s) for s in range(node.next_seq)]
    assert gw.counters.frames_lost == 0 and gw.next_seq == node.next_seq
    assert not node.ring  # all acknowledged
    got = all_packets(gw)
    want, _ = decode_bytes(stream, 1_000_000)
    assert got.n_packets == want.n_packets
    np.testing.assert_array_equal(got.offset - got.offset[0], want.offset)
    np.testing.assert_array_equal(got.distance_mm, want.distance_mm)
    np.testing.assert_allclose(got.t_s, want.t_s, rtol=0, atol=1e-6)
    assert gw.counters.corrupt_packets == 0 and gw.counters.bad_frames == 0


@settings(max_examples=40, deadline=None)
@given(ops=OPS, ring_frames=st.integers(1, 6))
def test_a_small_ring_loses_only_what_it_dropped_and_says_so(
    ops: list[tuple[str, int]], ring_frames: int
) -> None:
    stream = x2_stream(8, 120)
    w, _ = _run(ops, stream, [97, 250], ring_bytes=ring_frames * 600)
    node, gw = w.node, w.gw
    seqs = [s for _, s in w.delivered]
    assert seqs == sorted(set(seqs))
    lost = set(range(node.next_seq)) - set(seqs)
    # never more lost than the node dropped; the ones the gateway knew of are in its gaps
    assert len(lost) <= node.counters.ring_dropped_frames
    in_gaps = {s for g in gw.gaps for s in range(g.first_seq, g.last_seq + 1)}
    assert in_gaps <= lost
    assert gw.counters.frames_lost == len(in_gaps)
    assert gw.next_seq == node.next_seq


@settings(max_examples=60, deadline=None)
@given(
    actions=st.lists(
        st.tuples(
            st.sampled_from(["send", "drop", "dup", "swap", "ack", "cut"]), st.integers(0, 30)
        ),
        max_size=120,
    )
)
def test_an_adversarial_channel_never_breaks_the_gateways_promises(
    actions: list[tuple[str, int]],
) -> None:
    """Messages lost, duplicated and reordered anywhere: the gateway still delivers each
    frame at most once, in order, with the bytes the node made, and never raises."""
    stream = x2_stream(9, 80)
    node = NodeUplink(BOOT, UplinkConfig(max_frame_bytes=400))
    made: dict[int, bytes] = {}
    w = Wire(node, GatewayLink("n1", LinkConfig(ack_every_frames=2)))
    w.connect()
    w.deliver_up(1)
    w.deliver_down(1)
    chunks = chunks_of(stream, [180])
    for i, chunk in enumerate(chunks):
        w.now_us += 20_000
        sent = node.feed_samples(chunk, 1_000_000 if i == 0 else None, w.now_us)
        for raw in sent:
            header_len = int.from_bytes(raw[6:8], "little")  # DATA_COMPACT: 20 or 24
            made.setdefault(int.from_bytes(raw[8:12], "little"), raw[header_len:])
        w.send(sent)
    for op, k in actions:
        if op == "send":
            w.deliver_up(1, index=k % len(w.up) if w.up else 0)
        elif op == "drop" and w.up:
            w.up.pop(k % len(w.up))
        elif op == "dup" and w.up:
            w.up.insert(k % (len(w.up) + 1), w.up[k % len(w.up)])
        elif op == "swap" and len(w.up) > 1:
            i = k % (len(w.up) - 1)
            w.up[i], w.up[i + 1] = w.up[i + 1], w.up[i]
        elif op == "ack":
            w.deliver_down(1)
        elif op == "cut":
            w.cut()
            w.connect()
    seqs = [s for _, s in w.delivered]
    assert seqs == sorted(set(seqs))
    assert all(payload == made[seq] for seq, payload in w.payloads.items())
    c = w.gw.counters
    assert c.frames == len(seqs)
    # every sequence below the resume point was delivered or given up on, once
    assert c.frames + c.frames_lost == w.gw.next_seq
    received = c.frames + c.duplicates + c.late_frames + c.bad_frames + c.hellos
    assert received == c.messages
    # the only bad frames: data of a connection whose HELLO was lost
    assert set(c.bad_by_kind) <= {"FrameSequenceError"}
    # the delivered frames' packets, every one of them valid, come out of the decoder
    assert all_packets(w.gw).n_packets == c.packets


def test_acks_free_the_nodes_ring_and_welcome_resends_in_order() -> None:
    node = NodeUplink(BOOT, UplinkConfig(flush_after_us=0))
    stream = x2_stream(3, 10)
    frames = node.feed_samples(stream, 1_000_000, 2_000_000)
    assert frames == []  # not connected: kept
    assert len(node.ring) == 1
    hello_raw = node.connect()
    gw = GatewayLink("n1")
    gw.connected(EPOCH_S)
    ev = gw.receive(hello_raw, EPOCH_S)
    resent = node.on_message(ev.replies[0].encode(), 2_000_000)
    assert len(resent) == 1 and not DataFrame.resent.fget(  # type: ignore[attr-defined]
        protocol.decode_node_message(resent[0])
    )
    node.disconnect()
    w = decode_gateway_message(Welcome(BOOT, 0).encode())
    node.connect()
    again = node.on_message(w.encode(), 2_100_000)
    frame0 = protocol.decode_node_message(again[0])
    assert isinstance(frame0, DataFrame) and frame0.resent
    node.on_message(Ack(BOOT, 1).encode(), 2_200_000)
    assert not node.ring


def test_a_1_0_node_is_welcomed_at_1_0_and_compact_frames_count_their_packets() -> None:
    """The negotiated minor is the lower one; DATA and DATA_COMPACT frames are delivered
    alike, a compact frame's packets counted by walking them (its header states none)."""
    link = GatewayLink("n1")
    link.connected(EPOCH_S)
    ev = link.receive(Hello(BOOT, 0, 0, minor=0).encode(), EPOCH_S)
    (welcome,) = ev.replies
    assert isinstance(welcome, Welcome) and welcome.minor == 0
    link = GatewayLink("n2")
    link.connected(EPOCH_S)
    assert hello(link, EPOCH_S).minor == 1
    payload = encode_packet(0, 65, 641, [4000] * 8) * 3
    frames = [
        DataFrame(0, 1000, 3, payload).encode(),
        DataFrame(1, 2000, None, payload, compact=True).encode(),
        DataFrame(2, 3000, None, payload, dropped_packets=2, compact=True).encode(),
    ]
    assert [len(f) - len(payload) for f in frames] == [28, 20, 24]
    delivered = []
    for raw in frames:
        delivered += link.receive(raw, EPOCH_S + 1).deliveries
    assert [d.frame.seq for d in delivered] == [0, 1, 2]
    assert [d.frame.compact for d in delivered] == [False, True, True]
    c = link.counters
    assert (c.frames, c.packets, c.node_dropped_packets, c.payload_errors) == (3, 9, 2, 0)
    # A compact frame whose payload does not walk is delivered, counted as a payload error.
    ev = link.receive(DataFrame(3, 4000, None, bytes(24), compact=True).encode(), EPOCH_S + 2)
    assert len(ev.deliveries) == 1 and ev.deliveries[0].ring_start
    assert (link.counters.payload_errors, link.counters.packets) == (1, 9)
