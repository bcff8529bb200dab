"""The node client against a real WebSocket server driving GatewayLink (tests/conftest.py)."""

from __future__ import annotations

import asyncio
import os
import pty
import random
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from lidar_ips.core.capture import Record
from lidar_ips.core.x2 import PacketBatch, StreamDecoder, decode_bytes
from lidar_ips.errors import NodeAuthError, NodeLinkError, NodeVersionError, SourceError
from lidar_ips.ingest.file_source import read_capture, write_capture
from lidar_ips.ingest.node_client import (
    FIRMWARE_VERSION,
    Backoff,
    NodeClient,
    NodeClientConfig,
    StreamSummary,
    stream_url,
)
from lidar_ips.ingest.node_sources import NodeSource, capture_source, serial_source
from lidar_ips.ingest.uplink import UplinkConfig
from lidar_ips.protocol import CloseCode
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render
from stub_gateway import StubGateway, stub_gateways

TOKEN = "s3cret-token"


@pytest.fixture
def stub_gateway() -> Iterator[type[StubGateway]]:
    with stub_gateways() as make:
        yield make


FAST = Backoff(min_s=0.01, max_s=0.05)  # tests reconnect quickly; the policy is tested alone


@cache
def capture_records(seconds: float = 2.0, seed: int = 5) -> tuple[Record, ...]:
    # No record-time jitter: then a frame's one stamp predicts every sample time of the
    # records in it exactly, and the gateway's times must equal the offline decoder's.
    em = replace(ErrorModel.nominal(), timestamp_jitter_s=0.0)
    scene = build_scene("paper-room", seed=1, error_model=em)
    traj = parse_path("line:N,L", scene.true_site(), node_id="cart-1")
    cap = render(scene, "cart-1", traj, seconds=seconds, seed=seed)
    return tuple(Record(t, p) for t, p in cap.records)


def write_x2t(tmp_path: Path, seconds: float = 2.0) -> Path:
    path = tmp_path / "walk.x2t"
    write_capture(path, capture_records(seconds))
    return path


def replay(path: Path) -> NodeSource:
    """The capture as fast as possible, stamped with its own record times (rebased onto its
    first record's), so the gateway's sample times are the capture's."""
    return capture_source(path, base_us=read_capture(path)[0].t_us)


def decode_records(records: list[Record] | tuple[Record, ...]) -> PacketBatch:
    """What the offline pipeline reads from the capture: the reference."""
    dec = StreamDecoder()
    batch = dec.feed_many([(r.payload, r.t_us) for r in records])
    return PacketBatch.concat([batch, dec.finish()])


def config(gw: StubGateway, **kw: object) -> NodeClientConfig:
    args: dict[str, object] = {
        "gateway": gw.url,
        "node_id": "cart-1",
        "token": TOKEN,
        "backoff": FAST,
        "final_ack_timeout_s": 5.0,
    }
    args.update(kw)
    return NodeClientConfig(**args)  # type: ignore[arg-type]


def stream(cfg: NodeClientConfig, source: NodeSource) -> tuple[NodeClient, StreamSummary]:
    client = NodeClient(cfg, rng=random.Random(1))

    async def go() -> StreamSummary:
        return await asyncio.wait_for(client.run(source), 60)

    return client, asyncio.run(go())


def assert_same_packets(got: PacketBatch, want: PacketBatch, t_offset_s: float = 0.0) -> None:
    assert got.n_packets == want.n_packets
    np.testing.assert_array_equal(got.lsn, want.lsn)
    np.testing.assert_array_equal(got.ring_start, want.ring_start)
    np.testing.assert_array_equal(got.angle_deg, want.angle_deg)
    np.testing.assert_array_equal(got.distance_mm, want.distance_mm)
    # stamps are whole microseconds on the wire
    np.testing.assert_allclose(got.t_s - t_offset_s, want.t_s, rtol=0, atol=2e-6)


# --------------------------------------------------------------------------- URL, back-off


def test_stream_url_joins_the_endpoint_and_refuses_what_is_not_a_websocket_url() -> None:
    assert stream_url("ws://gw:8000", "cart-1") == "ws://gw:8000/api/v1/nodes/cart-1/stream"
    assert stream_url("wss://gw/lidar/", "a b") == "wss://gw/lidar/api/v1/nodes/a%20b/stream"
    for bad in ("http://gw:8000", "gw:8000", "ws://", "ws://gw?x=1"):
        with pytest.raises(NodeLinkError, match="gateway URL"):
            stream_url(bad, "cart-1")
    with pytest.raises(NodeLinkError, match="node id"):
        stream_url("ws://gw", "")


def test_backoff_doubles_to_its_cap_with_bounded_jitter() -> None:
    b = Backoff()
    rng = random.Random(3)
    delays = [[b.delay_s(n, rng) for _ in range(200)] for n in range(10)]
    for n, ds in enumerate(delays):
        base = min(30.0, 0.5 * 2**n)
        assert min(ds) >= base * 0.75
        assert max(ds) <= base * 1.25
        assert max(ds) - min(ds) > base * 0.3  # it does jitter
    assert max(delays[-1]) <= 37.5


# --------------------------------------------------------------------------- streaming


def test_a_replayed_capture_arrives_complete_and_in_order(
    tmp_path: Path, stub_gateway: type[StubGateway]
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    path = write_x2t(tmp_path)
    client, summary = stream(config(gw), replay(path))

    assert summary.complete, summary
    assert summary.reconnects == 0 and summary.resent == 0
    link = gw.links["cart-1"]
    assert link.counters.frames == summary.frames > 0
    assert link.counters.duplicates == link.counters.gaps == link.counters.bad_frames == 0
    assert link.counters.corrupt_packets == 0
    assert link.boot_id == client.uplink.boot_id
    assert link.next_seq == summary.frames
    assert_same_packets(gw.packets("cart-1"), decode_records(read_capture(path)))
    # STATUS went out with this client's version
    assert link.last_status is not None
    assert link.last_status.firmware_version == FIRMWARE_VERSION


def test_a_connection_dropped_mid_stream_gets_the_rest_resent(
    tmp_path: Path, stub_gateway: type[StubGateway]
) -> None:
    # 2 packets a frame, so a 2 s capture makes ~80 frames; connection 0 vanishes after 30
    # DATA messages, connection 1 after 25 (most of them resent), then all goes through.
    gw = stub_gateway({"cart-1": TOKEN}, drop_after=[30, 25]).start()
    path = write_x2t(tmp_path)
    cfg = config(gw, uplink=UplinkConfig(max_frame_bytes=200))
    _, summary = stream(cfg, replay(path))

    link = gw.links["cart-1"]
    assert gw.connections == 3
    assert summary.reconnects == 2 and summary.complete
    assert summary.resent > 0
    assert link.counters.gaps == link.counters.frames_lost == 0
    # Frames the gateway got but never acked are not sent again: WELCOME's resume point
    # frees them (duplicates would be allowed, and dropped, but there are none).
    assert link.counters.duplicates == 0
    assert link.counters.frames == summary.frames == link.next_seq
    assert_same_packets(gw.packets("cart-1"), decode_records(read_capture(path)))


def test_a_link_without_acks_is_declared_dead_and_the_ring_resent(
    tmp_path: Path, stub_gateway: type[StubGateway]
) -> None:
    # The first connection never acks (a gateway gone quiet, TCP still up): after
    # ack_timeout_s the client gives it up, reconnects, and the next one gets the ring.
    gw = stub_gateway({"cart-1": TOKEN}, silent_connections=1).start()
    path = write_x2t(tmp_path, 1.0)
    _, summary = stream(config(gw, ack_timeout_s=0.3), replay(path))

    link = gw.links["cart-1"]
    assert summary.complete
    assert gw.connections == 2 and summary.reconnects == 1
    assert link.counters.gaps == link.counters.duplicates == 0
    assert_same_packets(gw.packets("cart-1"), decode_records(read_capture(path)))


def test_wrong_or_missing_token_stops_at_once(
    tmp_path: Path, stub_gateway: type[StubGateway]
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    path = write_x2t(tmp_path, 0.5)
    with pytest.raises(NodeAuthError, match="wrong token for node cart-1") as err:
        stream(config(gw, token="nope"), capture_source(path))
    assert err.value.close_code == 403
    with pytest.raises(NodeAuthError, match="no node cart-2 is registered"):
        stream(config(gw, node_id="cart-2"), capture_source(path))
    assert gw.handshakes == 2  # one attempt each, no retry loop
    assert gw.connections == 0


@pytest.mark.parametrize(
    ("code", "error", "text"),
    [
        (CloseCode.VERSION_MISMATCH, NodeVersionError, "does not speak node ingest protocol 1"),
        (CloseCode.FORBIDDEN, NodeAuthError, "wrong token"),
        (CloseCode.UNAUTHORIZED, NodeAuthError, "missing or malformed token"),
    ],
)
def test_refusing_close_codes_stop_with_a_clear_error(
    tmp_path: Path,
    stub_gateway: type[StubGateway],
    code: int,
    error: type[NodeLinkError],
    text: str,
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}, close_code=code).start()
    path = write_x2t(tmp_path, 0.5)
    with pytest.raises(error, match=text) as err:
        stream(config(gw), capture_source(path))
    assert err.value.close_code == code
    assert f"close code {code}" in str(err.value)
    assert gw.connections == 1


def test_other_close_codes_are_retried(tmp_path: Path, stub_gateway: type[StubGateway]) -> None:
    gw = stub_gateway({"cart-1": TOKEN}, close_code=CloseCode.TRY_AGAIN_LATER).start()
    path = write_x2t(tmp_path, 0.5)
    client = NodeClient(config(gw), rng=random.Random(4))

    async def go() -> StreamSummary:
        task = asyncio.create_task(client.run(replay(path)))

        async def three_refusals() -> None:
            while gw.connections < 3:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(three_refusals(), 20)
        gw.close_code = None  # the gateway recovers
        return await asyncio.wait_for(task, 30)

    summary = asyncio.run(go())
    assert summary.complete
    assert gw.connections >= 4
    assert_same_packets(gw.packets("cart-1"), decode_records(read_capture(path)))


def test_an_unreachable_gateway_is_retried_until_the_final_timeout(tmp_path: Path) -> None:
    path = write_x2t(tmp_path, 0.5)
    cfg = NodeClientConfig(
        "ws://127.0.0.1:9", "cart-1", TOKEN, backoff=FAST, final_ack_timeout_s=0.3
    )
    _, summary = stream(cfg, capture_source(path))
    assert not summary.complete
    assert summary.unacked == summary.frames > 0
    assert summary.connections == 0


# --------------------------------------------------------------------------- sources


@pytest.fixture
def pty_port() -> Iterator[tuple[int, str]]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    yield master, port
    os.close(master)
    os.close(slave)


def test_a_serial_x2_through_a_pty_reaches_the_gateway(
    pty_port: tuple[int, str], stub_gateway: type[StubGateway]
) -> None:
    master, port = pty_port
    data = b"".join(r.payload for r in capture_records(1.0))
    gw = stub_gateway({"cart-1": TOKEN}).start()
    source = serial_source(port, max_bytes=len(data), timeout_s=0.05)

    def play() -> None:
        for i in range(0, len(data), 512):
            os.write(master, data[i : i + 512])
            time.sleep(0.002)

    writer = threading.Thread(target=play)
    t0 = time.monotonic()
    writer.start()
    _, summary = stream(config(gw), source)
    writer.join()
    t1 = time.monotonic()

    assert summary.complete
    got = gw.packets("cart-1")
    want, _ = decode_bytes(data)
    assert got.n_packets == want.n_packets
    np.testing.assert_array_equal(got.distance_mm, want.distance_mm)
    np.testing.assert_array_equal(got.angle_deg, want.angle_deg)
    # Receipt stamps are this process's monotonic clock at the read, back-dated by the wire
    # time of the bytes after the packet (a read's worth, 256 bytes = 22 ms) and its
    # samples' duration (<= 13 ms). (Later samples are counted on at 3000 Hz from their
    # frame's stamp, and the pty plays faster than an X2 does: they may run past t1.)
    assert t0 - 0.05 <= got.t_s[0] <= t1


def test_a_missing_serial_port_is_a_source_error() -> None:
    with pytest.raises(SourceError, match="cannot open serial port /dev/nonexistent-x2"):
        serial_source("/dev/nonexistent-x2")


def test_a_raw_capture_is_stamped_by_counting_samples(
    tmp_path: Path, stub_gateway: type[StubGateway]
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    data = b"".join(r.payload for r in capture_records(1.0))
    path = tmp_path / "walk.bin"
    path.write_bytes(data)
    _, summary = stream(config(gw), capture_source(path, base_us=1_000_000))
    assert summary.complete
    want, _ = decode_bytes(data)
    assert_same_packets(gw.packets("cart-1"), want, t_offset_s=1.0)


def collect(source: NodeSource) -> list[tuple[int | None, bytes, int]]:
    async def go() -> list[tuple[int | None, bytes, int]]:
        out = []
        async for t, d in source:
            out.append((t, d, time.monotonic_ns() // 1000))
        return out

    return asyncio.run(go())


def test_a_realtime_replay_is_a_live_source_paced_by_its_records(tmp_path: Path) -> None:
    path = write_x2t(tmp_path, 0.3)
    src = capture_source(path, realtime=True)
    assert src.live
    chunks = collect(src)
    assert len(chunks) == len(capture_records(0.3))
    for t, _, arrived in chunks:
        assert t is not None and arrived >= t - 1000
