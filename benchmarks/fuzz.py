"""Fuzz every parser of outside bytes: capture records, raw X2 streams, site and calibration
documents. Not part of the test suite (the suite has bounded hypothesis tests of the same
properties); run it with ``scripts/fuzz`` after a change to a parser.

Cases are seeded random mutations of valid seeds (bit flips, random bytes, 16/64-bit field
overwrites with edge values, insertions, deletions, duplications, truncation, splicing of two
seeds) plus plain random bytes; documents also get structural mutations (a JSON value
replaced by an edge value: huge, negative, NaN, wrong type, a long list). Each case must end
normally or with one of our errors (``LidarIpsError``); anything else is a *crash*. Each
case also runs under a 10 s alarm (a *hang* is a crash too), and the capture and raw
parsers must give the same result whatever the chunking (a mismatch is a crash as well).

Per parser it prints cases, crashes (by exception type, with the first reproducer's seed),
the max and mean time per case and the process's peak RSS, one parser per process so that
each peak is its own. Exit status 1 when any parser crashed.

Usage::

    .venv/bin/python benchmarks/fuzz.py [--cases 100000] [--seed 1]
        [--target capture|raw|site|calibration] [--site-entry MODULE:FUNCTION]
        [--calibration-entry MODULE:FUNCTION]

The document entries take ``bytes`` and return anything (raising our errors for bad input).
By default the site entry is ``lidar_ips.site_document.parse_site_bytes`` when it exists,
else :func:`lidar_ips.site_document.loads_site` behind a UTF-8 decode; the calibration entry
``lidar_ips.calibration_document.parse_calibration_bytes`` when it exists, else
``Calibration.from_document`` behind ``json.loads``. Inputs the wrapper itself refuses (not
UTF-8, not JSON) are counted as ``refused by wrapper``, not as crashes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import random
import resource
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from lidar_ips.errors import LidarIpsError

TARGETS = ("capture", "raw", "site", "calibration")
ALARM_S = 10
ROOT = Path(__file__).resolve().parents[1]


class RefusedError(Exception):
    """The fuzz wrapper's own refusal (not UTF-8 / not JSON): not the parser's verdict."""


class HangError(Exception):
    pass


# --------------------------------------------------------------------------- seeds


def _capture_seeds() -> list[bytes]:
    from lidar_ips.core.capture import encode_records
    from lidar_ips.sim.scenes import build_scene
    from lidar_ips.sim.trajectories import parse_path
    from lidar_ips.sim.x2_emulator import render

    scene = build_scene("paper-room", seed=2)
    traj = parse_path("static:M", scene.site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, 0.6, seed=3)
    recs = cap.records
    seeds = [encode_records(recs), encode_records(recs[:3]), encode_records(recs[-4:])]
    seeds.append(encode_records([(0, b""), (5, b"\xaa\x55"), (9, recs[0][1])]))
    return seeds


def _raw_seeds() -> list[bytes]:
    from lidar_ips.core.x2 import encode_packet, ring_start_packet

    seeds = [b"".join(p for _, p in _sim_records())]
    vec = json.loads((ROOT / "tests" / "vectors" / "x2_vectors.json").read_text())
    for v in vec.get("vectors", []):
        if isinstance(v, dict) and isinstance(v.get("hex"), str):
            seeds.append(bytes.fromhex(v["hex"]))
    seeds.append(ring_start_packet(10.0, 6.0) + encode_packet(0, 0x0501, 0x0881, [4000] * 8))
    return seeds


def _sim_records() -> list[tuple[int, bytes]]:
    from lidar_ips.sim.scenes import build_scene
    from lidar_ips.sim.trajectories import parse_path
    from lidar_ips.sim.x2_emulator import render

    scene = build_scene("paper-room", seed=2)
    traj = parse_path("static:M", scene.site, node_id="cart-1")
    return render(scene, "cart-1", traj, 0.4, seed=4).records


def _site_seeds() -> list[bytes]:
    out = []
    for name in ("paper-room.site.json", "paper-room.site.yaml"):
        out.append((ROOT / "examples" / name).read_bytes())
    return out


def _calibration_seeds() -> list[bytes]:
    from lidar_ips.core.calibration import Calibration
    from lidar_ips.site_document import load_site

    site = load_site(ROOT / "examples" / "paper-room.site.json")
    return [json.dumps(Calibration.uncalibrated(site).to_document()).encode()]


# --------------------------------------------------------------------------- targets


def _chunks(data: bytes, rng: random.Random) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        step = rng.choice((1, 2, 7, 10, 64, 300, 4096, 70000))
        out.append(data[pos : pos + step])
        pos += step
    return out


def _decode(chunks: list[tuple[bytes, int | None]]) -> tuple[Any, ...]:
    from lidar_ips.core.x2 import PacketBatch, RevolutionAssembler, StreamDecoder

    dec = StreamDecoder()
    asm = RevolutionAssembler(stats=dec.stats)
    revs = []
    parts = []
    for data, t in chunks:
        b = dec.feed(data, t)
        parts.append(b)
        revs += asm.push(b)
    b = dec.finish()
    parts.append(b)
    revs += asm.push(b)
    revs += asm.finish()
    batch = PacketBatch.concat(parts)
    return (
        batch.offset.tobytes(),
        batch.t_s.tobytes(),
        batch.angle_deg.tobytes(),
        tuple(sorted(dec.stats.as_dict().items())),
        tuple((r.index, r.t_s.size, r.complete) for r in revs),
    )


def target_capture(data: bytes, rng: random.Random) -> None:
    from lidar_ips.core.capture import RecordParser

    def frames(pieces: list[bytes]) -> list[tuple[bytes, int | None]]:
        p = RecordParser(resync=True)
        out = []
        for c in pieces:
            out += [(f.payload, f.t_us) for f in p.feed_frames(c)]
        out += [(f.payload, f.t_us) for f in p.finish_frames()]
        return out

    whole = frames([data])
    if _merged(frames(_chunks(data, rng))) != _merged(whole):
        raise AssertionError("record frames depend on the chunking")
    _decode(whole)
    plain = RecordParser()
    plain.feed(data)
    plain.finish()  # CaptureTruncatedError allowed


def _merged(frames: list[tuple[bytes, int | None]]) -> list[tuple[bytes, int | None]]:
    out: list[tuple[bytes, int | None]] = []
    for payload, t in frames:
        if t is None and out and out[-1][1] is None:
            out[-1] = (out[-1][0] + payload, None)
        elif t is not None or payload:
            out.append((payload, t))
    return out


def target_raw(data: bytes, rng: random.Random) -> None:
    whole = _decode([(data, None)])
    if _decode([(c, None) for c in _chunks(data, rng)]) != whole:
        raise AssertionError("decoding depends on the chunking")


def _entry(
    spec: str | None, default_module: str, default_name: str
) -> Callable[[bytes], Any] | None:
    if spec:
        module, _, name = spec.partition(":")
        fn: Callable[[bytes], Any] = getattr(importlib.import_module(module), name)
        return fn
    mod = importlib.import_module(default_module)
    found: Callable[[bytes], Any] | None = getattr(mod, default_name, None)
    return found


def _bytes_entry(fn: Callable[[bytes], Any]) -> Callable[[bytes, random.Random], None]:
    def run(data: bytes, rng: random.Random) -> None:
        fn(data)

    return run


def make_site_target(spec: str | None) -> Callable[[bytes, random.Random], None]:
    fn = _entry(spec, "lidar_ips.site_document", "parse_site_bytes")
    if fn is not None:
        return _bytes_entry(fn)
    from lidar_ips.site_document import loads_site

    def run(data: bytes, rng: random.Random) -> None:
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise RefusedError from exc
        loads_site(text)

    return run


def make_calibration_target(spec: str | None) -> Callable[[bytes, random.Random], None]:
    fn = _entry(spec, "lidar_ips.calibration_document", "parse_calibration_bytes")
    if fn is not None:
        return _bytes_entry(fn)
    from lidar_ips.core.calibration import Calibration

    def run(data: bytes, rng: random.Random) -> None:
        try:
            doc = json.loads(data)
        except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
            raise RefusedError from exc
        if not isinstance(doc, dict):
            raise RefusedError
        Calibration.from_document(doc)

    return run


# --------------------------------------------------------------------------- mutation

_EDGE16 = (0, 1, 0x7FFF, 0x8000, 0xFFFF, 40, 41, 0x55AA)
_EDGE64 = (0, 1, 2**63, 2**64 - 1, 2**40, 10**6, 10**12)
_EDGE_JSON: tuple[Any, ...] = (
    0, -1, 1e308, -1e308, 1e12, -1e12, 1e-12, "NaN", None, True, "", "x" * 1000, [], {},
    [0] * 2000, [[0, 0]] * 3000, 2**64, -(2**63),
)  # fmt: skip


def mutate(seeds: list[bytes], rng: random.Random, documents: bool) -> bytes:
    """One case: a seeded random mutation of a seed, or plain random bytes (1 case in 20)."""
    if rng.random() < 0.05:
        return rng.randbytes(rng.choice((0, 1, 10, 100, 3000)))
    data = bytearray(rng.choice(seeds))
    if documents and rng.random() < 0.5:
        structural = _mutate_document(bytes(data), rng)
        if structural is not None:
            return structural
    for _ in range(rng.choice((1, 1, 2, 3, 8))):
        op = rng.randrange(9)
        n = len(data)
        at = rng.randrange(n) if n else 0
        if op == 0 and n:
            data[at] ^= 1 << rng.randrange(8)
        elif op == 1 and n:
            data[at] = rng.randrange(256)
        elif op == 2 and n >= 2:
            at = min(at, n - 2)
            data[at : at + 2] = rng.choice(_EDGE16).to_bytes(2, "little")
        elif op == 3 and n >= 8:
            at = min(at, n - 8)
            data[at : at + 8] = rng.choice(_EDGE64).to_bytes(8, "little")
        elif op == 4:
            data[at:at] = rng.randbytes(rng.choice((1, 2, 10, 90)))
        elif op == 5 and n:
            del data[at : at + rng.choice((1, 2, 10, 90))]
        elif op == 6 and n:
            data = data[: rng.randrange(n + 1)]
        elif op == 7:
            other = rng.choice(seeds)
            cut = rng.randrange(len(other) + 1)
            data = data[:at] + other[cut:]
        elif op == 8 and n:
            span = data[at : at + rng.choice((2, 12, 90, 1000))]
            data[at:at] = span * rng.choice((1, 10, 100))
    return bytes(data)


def _mutate_document(data: bytes, rng: random.Random) -> bytes | None:
    try:
        doc = json.loads(data)
    except ValueError:
        try:
            import yaml

            doc = yaml.safe_load(data)
        except Exception:  # a seed that is not a document: no structure
            return None
    paths: list[tuple[Any, Any]] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k in list(node):
                paths.append((node, k))
                walk(node[k])
        elif isinstance(node, list):
            for i in range(len(node)):
                paths.append((node, i))
                walk(node[i])

    walk(doc)
    if not paths:
        return None
    for _ in range(rng.choice((1, 1, 2, 4))):
        parent, key = rng.choice(paths)
        choice = rng.random()
        try:
            if choice < 0.6:
                parent[key] = rng.choice(_EDGE_JSON)
            elif choice < 0.8 and isinstance(parent, dict):
                del parent[key]
            elif isinstance(parent[key], list) and parent[key]:
                parent[key] = parent[key] * rng.choice((2, 50, 500))
            else:
                parent[key] = str(parent[key])
        except (KeyError, IndexError, TypeError):
            continue
    text = json.dumps(doc, allow_nan=True).replace('"NaN"', "NaN")
    return text.encode()


# --------------------------------------------------------------------------- runner


def _alarm(signum: int, frame: FrameType | None) -> None:
    raise HangError(f"case over {ALARM_S} s")


def run_target(name: str, cases: int, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    seeds: list[bytes]
    fn: Callable[[bytes, random.Random], None]
    documents = name in ("site", "calibration")
    if name == "capture":
        seeds, fn = _capture_seeds(), target_capture
    elif name == "raw":
        seeds, fn = _raw_seeds(), target_raw
    elif name == "site":
        seeds, fn = _site_seeds(), make_site_target(args.site_entry)
    else:
        seeds, fn = _calibration_seeds(), make_calibration_target(args.calibration_entry)
    signal.signal(signal.SIGALRM, _alarm)
    crashes: Counter[str] = Counter()
    first: dict[str, str] = {}
    outcomes: Counter[str] = Counter()
    t_max = 0.0
    t_sum = 0.0
    for i in range(cases):
        case_rng = random.Random(f"{seed}:{name}:{i}")
        data = mutate(seeds, case_rng, documents)
        t0 = time.perf_counter()
        signal.alarm(ALARM_S)
        try:
            fn(data, case_rng)
            outcomes["accepted"] += 1
        except RefusedError:
            outcomes["refused by wrapper"] += 1
        except LidarIpsError:
            outcomes["our error"] += 1
        except Exception as exc:  # a crash is what we are looking for
            kind = f"{type(exc).__name__}: {str(exc)[:80]}"
            key = type(exc).__name__
            crashes[key] += 1
            first.setdefault(key, f"case {i} (seed {seed}): {kind}")
        finally:
            signal.alarm(0)
        dt = time.perf_counter() - t0
        t_max = max(t_max, dt)
        t_sum += dt
        if (i + 1) % 10_000 == 0 and i + 1 < cases:
            print(
                f"  {name}: {i + 1} cases, {sum(crashes.values())} crashes, "
                f"max {t_max * 1e3:.1f} ms",
                file=sys.stderr,
                flush=True,
            )
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "target": name,
        "cases": cases,
        "crashes": sum(crashes.values()),
        "crash_kinds": dict(crashes),
        "first_crashes": first,
        "outcomes": dict(outcomes),
        "max_case_ms": round(t_max * 1e3, 2),
        "mean_case_ms": round(t_sum / max(cases, 1) * 1e3, 3),
        "peak_rss_mb": round(rss_mb, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--cases", type=int, default=100_000, help="cases per parser (100000)")
    p.add_argument("--seed", type=int, default=1, help="seed of the mutations (1)")
    p.add_argument("--target", choices=TARGETS, action="append", help="parser (default: all)")
    p.add_argument("--site-entry", metavar="MODULE:FUNCTION", help="site bytes entry point")
    p.add_argument("--calibration-entry", metavar="MODULE:FUNCTION", help="calibration entry")
    p.add_argument("--json", action="store_true", help="one JSON line per parser")
    args = p.parse_args(argv)
    targets = args.target or list(TARGETS)
    if len(targets) > 1:
        # One process per parser: each peak RSS is that parser's own.
        failed = False
        for t in targets:
            cmd = [sys.executable, __file__, "--target", t, "--cases", str(args.cases)]
            cmd += ["--seed", str(args.seed)]
            if args.site_entry:
                cmd += ["--site-entry", args.site_entry]
            if args.calibration_entry:
                cmd += ["--calibration-entry", args.calibration_entry]
            if args.json:
                cmd.append("--json")
            failed |= subprocess.run(cmd, check=False).returncode != 0
        return 1 if failed else 0
    result = run_target(targets[0], args.cases, args.seed, args)
    if args.json:
        print(json.dumps(result), flush=True)
    else:
        print(
            f"{result['target']:<12} cases {result['cases']:>7}  crashes {result['crashes']:>5}  "
            f"max {result['max_case_ms']:>8.2f} ms/case  mean {result['mean_case_ms']:>7.3f} ms  "
            f"peak RSS {result['peak_rss_mb']:>6.1f} MB  {result['outcomes']}",
            flush=True,
        )
        for line in result["first_crashes"].values():
            print(f"    crash: {line}", flush=True)
    return 1 if result["crashes"] else 0


if __name__ == "__main__":
    sys.exit(main())
