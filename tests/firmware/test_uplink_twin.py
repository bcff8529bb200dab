"""The firmware core's Uplink (C++, via build/firmware/host/x2node-trace) and the Python
reference NodeUplink (server/lidar_ips/ingest/uplink.py) run the same random scenarios:
X2 bytes with garbage and corrupt packets fed in random chunks, flush timers, connects and
disconnects, WELCOMEs (some lowering max_frame_bytes), ACKs, ERRORs, malformed gateway
messages, UART errors and STATUS. Every message each side sends must be the same bytes."""

from __future__ import annotations

import random
import subprocess

import pytest

from lidar_ips.core.x2 import encode_packet, ring_start_packet
from lidar_ips.ingest.uplink import NodeUplink, UplinkConfig
from lidar_ips.protocol import Ack, ErrorMessage, Welcome

from .test_x2node_host import BUILD, _binary

TRACE = BUILD / "host" / "x2node-trace"


def _stream(rng: random.Random, packets: int) -> bytes:
    out = [b"\xa5\x5a\x14\x00\x00\x00\x04", b"\x00\xaa"]
    for i in range(packets):
        if i % 13 == 0:
            out.append(ring_start_packet(float(rng.randrange(360)), 6.0))
        lsn = rng.randint(1, 40)
        fsa = rng.randrange(0, 0x7FFF) * 2 + 1
        pkt = bytearray(encode_packet(0, fsa, fsa + 2, [rng.randrange(30000) for _ in range(lsn)]))
        if rng.random() < 0.05:
            pkt[rng.randrange(len(pkt))] ^= 1 << rng.randrange(8)
        out.append(bytes(pkt))
        if rng.random() < 0.1:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randint(1, 9))))
    return b"".join(out)


def _scenario(seed: int) -> tuple[tuple[int, int, int, int], list[tuple[str, ...]]]:
    rng = random.Random(seed)
    ring_bytes = rng.choice([600, 2000, 8000, 98304])
    max_frame = rng.choice([200, 600, 2048])
    flush = rng.choice([5000, 15000, 60000])
    boot = rng.randrange(1, 2**32)
    stream = _stream(rng, 400)
    ops: list[tuple[str, ...]] = []
    now = 1_000_000
    at = 0
    py = NodeUplink(boot, UplinkConfig(max_frame, flush, ring_bytes))
    samples = rng.random() < 0.5
    applied = 0
    while at < len(stream):
        n = rng.randint(1, 300)
        chunk = stream[at : at + n]
        at += n
        now += rng.randint(0, 20000)
        if samples:
            t = str(now - 5000) if rng.random() < 0.7 else "-"
            ops.append(("S", chunk.hex() or "-", t, str(now)))
        else:
            ops.append(("R", chunk.hex() or "-", str(now)))
        r = rng.random()
        if r < 0.2:
            ops.append(("P", str(now + rng.randint(0, 30000))))
        elif r < 0.25:
            ops.append(("C",))
            if rng.random() < 0.8:  # usually welcomed at once
                seq = rng.randint(py.oldest_seq, py.next_seq)
                ops.append(("M", Welcome(boot, seq).encode().hex(), str(now)))
        elif r < 0.3:
            ops.append(("D",))
        elif r < 0.45:
            # A gateway message about a plausible point of the stream (the script does not
            # know the ring: it names seqs around what the Python twin has).
            lo, hi = py.oldest_seq, py.next_seq
            seq = rng.randint(max(0, lo - 2), hi + 1)
            kind = rng.random()
            if kind < 0.4:
                msg = Welcome(boot, seq, max_frame_bytes=rng.choice([2048, 300, 118])).encode()
            elif kind < 0.8:
                msg = Ack(boot if rng.random() < 0.9 else boot ^ 1, seq).encode()
            elif kind < 0.9:
                msg = ErrorMessage(7, "bad payload", seq).encode()
            else:
                msg = Ack(boot, seq).encode()[: rng.randint(0, 15)]
            ops.append(("M", msg.hex() or "-", str(now)))
        elif r < 0.5:
            ops.append(("U", str(rng.randint(0, 3)), str(rng.randint(0, 1))))
        elif r < 0.55:
            ops.append(("T", str(now)))
        elif r < 0.57:
            ops.append(("F",))
        for op in ops[applied:]:  # keep the twin in step to pick plausible seqs
            _apply(py, op, [])
        applied = len(ops)
    return (ring_bytes, max_frame, flush, boot), ops


def _apply(up: NodeUplink, op: tuple[str, ...], out: list[bytes]) -> None:
    kind = op[0]
    data = bytes.fromhex(op[1]) if kind in "RSM" and op[1] != "-" else b""
    if kind == "R":
        out += up.feed_received(data, int(op[2]))
    elif kind == "S":
        out += up.feed_samples(data, None if op[2] == "-" else int(op[2]), int(op[3]))
    elif kind == "P":
        out += up.poll(int(op[1]))
    elif kind == "F":
        out += up.flush()
    elif kind == "C":
        out.append(up.connect())
    elif kind == "D":
        up.disconnect()
    elif kind == "M":
        out += up.on_message(data, int(op[2]))
    elif kind == "U":
        up.note_uart_errors(int(op[1]), int(op[2]))
    elif kind == "T":
        out.append(up.status(int(op[1]), "trace"))


@pytest.mark.parametrize("seed", range(12))
def test_the_cpp_core_sends_what_the_python_reference_sends(seed: int) -> None:
    _binary()
    head, ops = _scenario(seed)
    ring_bytes, max_frame, flush, boot = head
    script = " ".join(map(str, head)) + "\n" + "".join(" ".join(op) + "\n" for op in ops)
    run = subprocess.run([str(TRACE)], input=script.encode(), capture_output=True, check=True)
    cpp = run.stdout.decode().split()
    ref = NodeUplink(boot, UplinkConfig(max_frame, flush, ring_bytes))
    want: list[bytes] = []
    for op in ops:
        _apply(ref, op, want)
    assert len(want) > 20
    assert [m.hex() for m in want] == cpp
