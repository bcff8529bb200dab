"""Decode throughput of ``lidar_ips.core.x2`` on one core, in samples per second.

Builds a realistic X2 byte stream (untimed): ~6 Hz revolutions of 500 samples, each a
ring-start packet followed by 40-sample packets (the last one shorter), random distances
with some zeros, and a few bytes of garbage every ~100 packets. Then times

* ``decode_bytes`` over the whole stream at once,
* ``StreamDecoder`` fed 1 KiB and 64 KiB chunks, each with a record timestamp (as when
  replaying an ``.x2t`` capture), plus ``finish()``,
* ``StreamDecoder.feed_many`` over the same 1 KiB records (one call),

and prints samples/s and "X2 streams in real time" (samples/s / 3000). With ``tracemalloc``
it also reports the peak Python/numpy memory per MB of input. The target is at least
10 million samples/s (3000+ real-time streams).

Usage: ``.venv/bin/python benchmarks/decode.py [--seconds 600] [--repeat 3] [--no-memory]``
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from lidar_ips.core.x2 import (
    SAMPLE_RATE_HZ,
    StreamDecoder,
    angle_to_raw,
    decode_bytes,
    encode_packet,
    ring_start_packet,
)

SAMPLES_PER_REV = 500  # 3000 Hz / 6 Hz


def build_stream(seconds: float, seed: int = 1) -> tuple[bytes, int]:
    """X2 bytes for ``seconds`` of scanning and the number of samples in them."""
    rng = np.random.default_rng(seed)
    parts: list[bytes] = []
    n_samples = 0
    n_revs = round(seconds * SAMPLE_RATE_HZ / SAMPLES_PER_REV)
    step = 360.0 / SAMPLES_PER_REV
    n_packets = 0
    for _ in range(n_revs):
        start = float(rng.uniform(340.0, 350.0))
        parts.append(ring_start_packet(start, freq_hz=6.0))
        n_samples += 1
        done = 0
        while done < SAMPLES_PER_REV:
            lsn = min(40, SAMPLES_PER_REV - done)
            fsa = (start + done * step) % 360.0
            lsa = (fsa + (lsn - 1) * step) % 360.0
            words = rng.integers(480, 32000, lsn)
            words[rng.random(lsn) < 0.1] = 0
            parts.append(encode_packet(0, angle_to_raw(fsa), angle_to_raw(lsa), words))
            done += lsn
            n_samples += lsn
            n_packets += 1
            if n_packets % 100 == 0:
                parts.append(rng.integers(0, 256, int(rng.integers(1, 8)), np.uint8).tobytes())
    return b"".join(parts), n_samples


def one_shot(data: bytes) -> int:
    batch, _ = decode_bytes(data, t_us=0)
    return batch.n_samples


def chunked(chunk: int) -> Callable[[bytes], int]:
    def run(data: bytes) -> int:
        dec = StreamDecoder()
        n = 0
        # Record time stamps: the nominal time of the chunk's first byte (115200 8N1).
        us_per_byte = 1e6 * 10 / 115200
        for off in range(0, len(data), chunk):
            n += dec.feed(data[off : off + chunk], t_us=int(off * us_per_byte)).n_samples
        return n + dec.finish().n_samples

    return run


def records(chunk: int) -> Callable[[bytes], int]:
    def run(data: bytes) -> int:
        dec = StreamDecoder()
        us_per_byte = 1e6 * 10 / 115200
        recs = (
            (data[off : off + chunk], int(off * us_per_byte)) for off in range(0, len(data), chunk)
        )
        return dec.feed_many(recs).n_samples + dec.finish().n_samples

    return run


def best_time(fn: Callable[[bytes], int], data: bytes, repeat: int) -> tuple[float, float, int]:
    """Best wall-clock and best CPU time over ``repeat`` runs, and the samples decoded."""
    wall = cpu = float("inf")
    n = 0
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        n = fn(data)
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, n


def peak_memory(fn: Callable[[bytes], int], data: bytes) -> float:
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn(data)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="stream length (X2 time)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; best is printed")
    ap.add_argument("--no-memory", action="store_true", help="skip the tracemalloc pass")
    args = ap.parse_args()

    t0 = time.perf_counter()
    data, n_samples = build_stream(args.seconds)
    mb = len(data) / 1e6
    print(
        f"stream: {args.seconds:.0f} s of X2 data, {len(data):,} bytes, {n_samples:,} samples "
        f"(built in {time.perf_counter() - t0:.1f} s, not timed)"
    )
    cases: list[tuple[str, Callable[[bytes], int]]] = [
        ("decode_bytes one-shot", one_shot),
        ("StreamDecoder 1 KiB chunks", chunked(1024)),
        ("StreamDecoder 64 KiB chunks", chunked(65536)),
        ("feed_many, 1 KiB records", records(1024)),
    ]
    print(
        "Rates from CPU time (the machine may be shared; wall time shown too).\n"
        f"{'case':28s} {'wall s':>7s} {'cpu s':>7s} {'Msamples/s':>11s} {'x real time':>12s}"
        f" {'peak MB/MB':>11s}"
    )
    for name, fn in cases:
        wall, cpu, n = best_time(fn, data, args.repeat)
        if n != n_samples:
            raise SystemExit(f"{name}: decoded {n} samples, built {n_samples}")
        rate = n / cpu
        mem = "" if args.no_memory else f"{peak_memory(fn, data) / mb:11.1f}"
        print(
            f"{name:28s} {wall:7.3f} {cpu:7.3f} {rate / 1e6:11.2f} "
            f"{rate / SAMPLE_RATE_HZ:12.0f} {mem}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
