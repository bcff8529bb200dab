"""GENERATOR of ``tests/vectors/x2_vectors.json`` (golden X2 byte streams). Do not edit the JSON.

Regenerate:  ``.venv/bin/python tests/vectors/generate.py``          (rewrites the JSON)
Check:       ``.venv/bin/python tests/vectors/generate.py --check``  (exit 1 if it differs)

The expected values are computed here, **independently of** ``lidar_ips.core.x2``:

* by :func:`reference_decode`, a deliberately plain, byte-at-a-time pure-Python decoder
  written from ``docs/research/x2-protocol.md`` (sections 1.3-1.9, 1.13) and
  ``docs/protocol-x2.md``; it shares no code with the production decoder;
* for V1-V7 the reference decoder is additionally checked against the worked values printed
  in the research note (section 3.3), which were themselves cross-checked there with lds2d
  and PyLidar3. Generation fails if any of them disagrees by more than the note's rounding.

File layout (kept simple for the C++ host tests of the firmware, which read the same file):
``{"format", "generated_by", "angle_decimals", "vectors": [...]}``; each vector is
``{"name", "why", "hex", "expect": {"packets": [...], "samples": [[angle_deg, distance_mm],
...], "counters": {...}}}``. ``hex`` is the byte stream (pairs separated by spaces), decoded
in one go and flushed at its end. Packets: ``offset`` (byte offset of ``AA 55``), ``ct``,
``lsn``, ``ring_start``, ``freq_hz`` (CT>>1 / 10 on ring-start packets, ``null`` when those
bits are 0 or the packet is ordinary), ``fsa_deg``/``lsa_deg`` (first-level, exact multiples
of 1/64), ``checksum`` (the CS field). Samples are every sample of every accepted packet in
stream order, zero distances included: corrected X2 angle in [0, 360) rounded to 6 decimals
(compare modulo 360 with a tolerance of 1e-4 deg in float32, 1e-6 in double) and distance in
mm (Si/4, exact).
"""

from __future__ import annotations

import json
import math
import random
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

JSON_PATH = Path(__file__).with_name("x2_vectors.json")
ANGLE_DECIMALS = 6
NOTE_TOLERANCE_DEG = 5.1e-5
"""The note prints angles to 4 decimals."""

# --------------------------------------------------------------------------- reference decoder


@dataclass
class RefResult:
    packets: list[dict[str, Any]] = field(default_factory=list)
    samples: list[tuple[float, float]] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)


def _u16(data: bytes, i: int) -> int:
    return data[i] | (data[i + 1] << 8)


def _correction_deg(d: float) -> float:
    # Note section 1.8: atan(21.8 (155.3 - d) / (155.3 d)), none for d = 0.
    if d == 0:
        return 0.0
    return math.degrees(math.atan(21.8 * (155.3 - d) / (155.3 * d)))


def reference_decode(data: bytes) -> RefResult:
    """Decode a complete stream the slow, obvious way.

    Hunt for ``AA 55``; classify the candidate in the order LSN (0 or > 40) -> check bits
    (bit 0 of bytes 4 and 6) -> checksum, where a test needing bytes past the end of the
    stream makes the candidate *truncated*. An accepted packet moves the search past its
    end; any rejection restarts the search one byte after the ``AA``.
    """
    n = len(data)
    res = RefResult()
    c = dict.fromkeys(
        (
            "packets",
            "checksum_errors",
            "lsn_errors",
            "checkbit_errors",
            "truncated_packets",
            "bytes_skipped",
            "info_frames",
            "revolutions",
        ),
        0,
    )
    spans: list[tuple[int, int]] = []
    pos = 0
    while pos < n - 1:
        if not (data[pos] == 0xAA and data[pos + 1] == 0x55):
            pos += 1
            continue
        s = pos
        if s + 3 >= n:
            c["truncated_packets"] += 1
            pos = s + 1
            continue
        lsn = data[s + 3]
        if lsn == 0 or lsn > 40:
            c["lsn_errors"] += 1
            pos = s + 1
            continue
        if s + 6 >= n:
            c["truncated_packets"] += 1
            pos = s + 1
            continue
        if not (data[s + 4] & 1) or not (data[s + 6] & 1):
            c["checkbit_errors"] += 1
            pos = s + 1
            continue
        end = s + 10 + 2 * lsn
        if end > n:
            c["truncated_packets"] += 1
            pos = s + 1
            continue
        cs = 0x55AA ^ _u16(data, s + 2) ^ _u16(data, s + 4) ^ _u16(data, s + 6)
        for k in range(lsn):
            cs ^= _u16(data, s + 10 + 2 * k)
        if cs != _u16(data, s + 8):
            c["checksum_errors"] += 1
            pos = s + 1
            continue
        # Accepted.
        ct = data[s + 2]
        fsa = (_u16(data, s + 4) >> 1) / 64.0
        lsa = (_u16(data, s + 6) >> 1) / 64.0
        ring = bool(ct & 1)
        freq = (ct >> 1) / 10.0 if ring and (ct >> 1) else None
        diff = lsa - fsa
        if diff < 0:
            diff += 360.0
        for k in range(lsn):
            d = _u16(data, s + 10 + 2 * k) / 4.0
            a = fsa if lsn == 1 else fsa + diff * k / (lsn - 1)
            a = (a + _correction_deg(d)) % 360.0
            res.samples.append((a, d))
        res.packets.append(
            {
                "offset": s,
                "ct": ct,
                "lsn": lsn,
                "ring_start": ring,
                "freq_hz": freq,
                "fsa_deg": fsa,
                "lsa_deg": lsa,
                "checksum": _u16(data, s + 8),
            }
        )
        spans.append((s, end))
        c["packets"] += 1
        c["revolutions"] += int(ring)
        pos = end
    c["bytes_skipped"] = n - sum(e - s for s, e in spans)
    for i in range(n - 1):
        if data[i] == 0xA5 and data[i + 1] == 0x5A and not any(s <= i < e for s, e in spans):
            c["info_frames"] += 1
    res.counters = c
    return res


# --------------------------------------------------------------------------- packet builder


def raw_angle(deg: float, check_bit: int = 1) -> int:
    """FSA/LSA field: 1/64 degree units over a check bit (note section 3.3)."""
    return ((round(deg * 64) % 23040) << 1) | check_bit


def build_packet(
    ct: int,
    fsa_raw: int,
    lsa_raw: int,
    words: list[int],
    *,
    lsn: int | None = None,
    cs_xor: int = 0,
) -> bytes:
    """One packet; ``lsn`` overrides the sample count byte, ``cs_xor`` corrupts the CS."""
    n = len(words) if lsn is None else lsn
    cs = 0x55AA ^ (ct | (n << 8)) ^ fsa_raw ^ lsa_raw
    for w in words:
        cs ^= w
    cs ^= cs_xor
    out = bytearray([0xAA, 0x55, ct, n])
    for v in (fsa_raw, lsa_raw, cs & 0xFFFF, *words):
        out += bytes([v & 0xFF, v >> 8])
    return bytes(out)


def hx(s: str) -> bytes:
    return bytes.fromhex(s)


def garbage(rng: random.Random, n: int, forbid: tuple[int, ...] = (0xAA, 0xA5)) -> bytes:
    """Random bytes without header bytes (so they cannot form AA 55 or A5 5A)."""
    out = bytearray()
    while len(out) < n:
        b = rng.randrange(256)
        if b not in forbid:
            out.append(b)
    return bytes(out)


# --------------------------------------------------------------------------- note values

V1 = hx("aa 55 01 01 53 ae 53 ae ab 54 00 00")
V2 = hx("aa 55 00 28 e5 6f bd 79 52 19 a0 0f" + " 00" * 76 + " 00 7d")
V3 = hx("aa 55 00 08 01 05 81 08 17 07 00 00 e0 01 6d 02 d0 07 a1 0f 42 1f 83 3e 00 7d")
V4 = hx("aa 55 00 05 81 b1 81 01 da f7 70 17 70 17 70 17 70 17 70 17")
V5 = hx("aa 55 8d 01 41 00 41 00 27 54 00 00")
V6 = V3[:12] + b"\xe1" + V3[13:]
V7 = hx(
    "54 50 00 00 00 00 00 00 00 00 AA 55 01 01 99 AF 99 AF AB 54 00 00 AA 55 00 28 D9 AF 1F 05"
    " 34 91 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 DC 2D 00 00"
    " 00 00 1C 7C 18 7D 04 7E 34 7D 30 7C F4 7A 2C 7A 88 79 F8 78 34 78 0C 77 10 76 18 75 48 74"
    " 00 00 A8 4E 8C 4E 18 4F BC 4F 00 00 00 00 7C 39 E4 39 00 00 48 6C AA 55 00 22 5F 05 4D 0D"
    " AC 13 DC 6B 44 68 00 6B 50 6A C8 69 50 69 84 68 84 67 48 67 CC 66 68 66 DC 65 84 65 44 65"
    " BC 64 54 64 C4 63 88 63 F0 62 24 63 7C 63 28 63 A0 61 00 00 00 00 00 00 00 00 00 00 00 00"
    " 00 00 00 00 00 00 00 00 00 00 AA 55 00 28 8D 0D DF 16 7C 3C 00 00 00 00 00 00 00 00 98 5B"
    " E0 5B 40 5C 68 5C 10 5C E4 5B 80 5B 84 58 48 58 34 58 28 58 E4 5A 80 5A 74 5A 34 5A 20 5A"
    " 1C 5A E0 59"
)

# (angle_deg, distance_mm) as printed in the note, section 3.3.
NOTE_SAMPLES: dict[str, list[tuple[float, float]]] = {
    "V1": [(348.6406, 0.0)],
    "V3": [
        (10.0000, 0.0),
        (13.3646, 120.0),
        (12.0026, 155.25),
        (7.4725, 500.0),
        (7.2375, 1000.25),
        (7.6226, 2000.5),
        (8.3158, 4000.75),
        (9.1626, 8000.0),
    ],
    "V4": [(347.8276 + 2 * i, 1500.0) for i in range(5)],
    "V5": [(0.5, 0.0)],
}
NOTE_V2_FIRST_LAST = ((217.0191, 1000.0), (235.6313, 8000.0))
NOTE_V7_NONZERO = [
    (349.8214, 2935.0),
    (350.9846, 7943.0),
    (351.4589, 8006.0),
    (351.9334, 8065.0),
    (352.4099, 8013.0),
    (352.8867, 7948.0),
    (353.3638, 7869.0),
    (353.8404, 7819.0),
    (354.3168, 7778.0),
    (354.7931, 7742.0),
    (355.2697, 7693.0),
    (355.7468, 7619.0),
    (356.2237, 7556.0),
    (356.7006, 7494.0),
    (357.1773, 7442.0),
    (358.2072, 5034.0),
    (358.6831, 5027.0),
    (359.1570, 5062.0),
    (359.6306, 5103.0),
    (1.1503, 3679.0),
    (1.6235, 3705.0),
    (2.4206, 6930.0),
]
# Packet fields printed in the note: name -> [(ct, lsn, fsa_deg, lsa_deg, checksum, freq)].
NOTE_PACKETS: dict[str, list[tuple[int, int, float, float, int, float | None]]] = {
    "V1": [(0x01, 1, 348.640625, 348.640625, 0x54AB, None)],
    "V2": [(0x00, 40, 223.78125, 243.46875, 0x1952, None)],
    "V3": [(0x00, 8, 10.0, 17.0, 0x0717, None)],
    "V4": [(0x00, 5, 355.0, 3.0, 0xF7DA, None)],
    "V5": [(0x8D, 1, 0.5, 0.5, 0x5427, 7.0)],
}


def _wrapped(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def check_note_values(name: str, res: RefResult) -> None:
    """Fail generation if the reference decoder disagrees with the research note."""

    def close(got: list[tuple[float, float]], want: list[tuple[float, float]]) -> None:
        if len(got) != len(want):
            raise AssertionError(f"{name}: {len(got)} samples, note has {len(want)}")
        for (ga, gd), (wa, wd) in zip(got, want, strict=True):
            if _wrapped(ga, wa) > NOTE_TOLERANCE_DEG or gd != wd:
                raise AssertionError(f"{name}: sample ({ga}, {gd}) vs note ({wa}, {wd})")

    if name in NOTE_SAMPLES:
        close(res.samples, NOTE_SAMPLES[name])
    if name == "V2":
        close([res.samples[0], res.samples[-1]], list(NOTE_V2_FIRST_LAST))
        if any(d != 0 for _, d in res.samples[1:-1]):
            raise AssertionError("V2: inner samples must be 0")
    if name == "V7":
        close([s for s in res.samples if s[1] > 0], NOTE_V7_NONZERO)
        c = res.counters
        if (c["packets"], c["checksum_errors"], c["truncated_packets"]) != (2, 1, 1):
            raise AssertionError(f"V7: note says 2 valid, 1 corrupt, 1 truncated; got {c}")
        if res.packets[0]["ct"] != 0x01 or res.packets[1]["lsn"] != 40:
            raise AssertionError("V7: expected a ring start then a 40-sample packet")
    if name in NOTE_PACKETS:
        got = [
            (p["ct"], p["lsn"], p["fsa_deg"], p["lsa_deg"], p["checksum"], p["freq_hz"])
            for p in res.packets
        ]
        if got != NOTE_PACKETS[name]:
            raise AssertionError(f"{name}: packets {got} vs note {NOTE_PACKETS[name]}")
    if name == "V6" and res.counters["checksum_errors"] != 1:
        raise AssertionError("V6: the note says the checksum must fail")


# --------------------------------------------------------------------------- the vectors


def vector_inputs() -> list[tuple[str, str, bytes]]:
    """(name, why, bytes) of every golden vector, in file order."""
    rng = random.Random(20240601)
    out: list[tuple[str, str, bytes]] = [
        ("V1", "SDK-doc zero packet: ring start, frequency bits 0, CS 0x54AB.", V1),
        (
            "V2",
            "SDK-doc angle example as a 40-sample packet: interpolation over LSN-1 steps.",
            V2,
        ),
        ("V3", "Main worked example: 8 samples, correction sign change at 155.3 mm.", V3),
        ("V4", "Packet crossing 0 degrees (LSA < FSA): diff + 360.", V4),
        ("V5", "Ring start with frequency bits (7.0 Hz) in the full-CT checksum.", V5),
        ("V6", "V3 with one sample byte flipped: checksum mismatch, rejected.", V6),
        (
            "V7",
            "Real device capture fragment: garbage, ring start, 40 samples across 0, "
            "a corrupt packet and a truncated one.",
            V7,
        ),
    ]

    out.append(
        (
            "truncated_packet",
            "V3 then the first 15 bytes of V4: the cut packet is truncated, not an error.",
            V3 + V4[:15],
        )
    )
    out.append(
        (
            "truncated_header",
            "Stream ends 3 bytes into a header (LSN not yet seen): truncated.",
            V3 + hx("aa 55 00"),
        )
    )
    out.append(
        (
            "lone_trailing_aa",
            "A final AA with no 55 after it is a skipped byte, not a truncated packet.",
            V3 + hx("aa"),
        )
    )
    out.append(
        (
            "garbage_between_packets",
            "Random bytes (no AA or A5) before, between and after valid packets.",
            garbage(rng, 17) + V5 + garbage(rng, 5) + V3 + garbage(rng, 1) + V4 + garbage(rng, 9),
        )
    )
    info_payload = bytes([0x04, 0x01, 0x02, 0x01]) + bytes(range(0x30, 0x40))
    out.append(
        (
            "a5_power_on_frames",
            "Power-on response header and the device-info frame with its 20-byte payload "
            "are skipped and counted as info frames.",
            hx("a5 5a 05 00 00 40 81") + hx("a5 5a 14 00 00 00 04") + info_payload + V1 + V3,
        )
    )
    zero_lsn = build_packet(0x00, raw_angle(20.0), raw_angle(21.0), [])
    out.append(
        (
            "lsn_zero",
            "A header claiming LSN 0 (with a consistent checksum) is an LSN error.",
            zero_lsn + V3,
        )
    )
    lsn41 = build_packet(0x00, raw_angle(30.0), raw_angle(60.0), [4000] * 41)
    lsn80 = build_packet(0x00, raw_angle(60.0), raw_angle(120.0), [4000] * 80)
    out.append(
        (
            "lsn_over_40",
            "Otherwise valid packets with LSN 41 and 80 (G4 size) are LSN errors; "
            "the search resumes after their AA and finds V3.",
            lsn41 + lsn80 + V3,
        )
    )
    bad_fsa = build_packet(0x00, raw_angle(40.0, check_bit=0), raw_angle(41.0), [4000] * 4)
    bad_lsa = build_packet(0x00, raw_angle(42.0), raw_angle(43.0, check_bit=0), [4000] * 4)
    out.append(
        (
            "checkbit_rejection",
            "FSA check bit 0 in one packet and LSA check bit 0 in the next (checksums "
            "consistent): both are check-bit errors.",
            bad_fsa + bad_lsa + V4,
        )
    )
    # Samples 0x55AA (bytes AA 55) and, further on, the whole of V1 as sample data.
    inner = [V1[i] | (V1[i + 1] << 8) for i in range(0, len(V1), 2)]
    outer_words = [0x55AA, 0x1000, *inner, 0x55AA, 0x2000]
    outer = build_packet(0x00, raw_angle(100.0), raw_angle(106.75), outer_words)
    out.append(
        (
            "false_header_in_samples",
            "A valid packet whose samples contain AA 55 and a complete valid packet (V1): "
            "those are data, neither decoded nor counted.",
            outer + V3,
        )
    )
    corrupt_outer = build_packet(
        0x00, raw_angle(100.0), raw_angle(106.75), outer_words, cs_xor=0x0100
    )
    out.append(
        (
            "corrupt_packet_hiding_valid_packet",
            "The same packet with a bad checksum: rejected, and the V1 inside it is found.",
            corrupt_outer + V3,
        )
    )
    false_hdr = hx("aa 55 00 14 03 00 03 00 00 00")  # claims 20 samples = 50 bytes
    out.append(
        (
            "false_header_in_garbage",
            "A false AA 55 whose claimed 50-byte span covers V3 and part of V4: its "
            "checksum fails and the search resumes one byte after its AA.",
            false_hdr + V3 + V4,
        )
    )
    out.append(
        (
            "aa_aa_55",
            "AA AA 55 and AA AA AA 55: only the AA right before 55 starts a header.",
            hx("aa") + V3 + hx("aa aa") + V4,
        )
    )
    ordinary_ct = build_packet(0x02, raw_angle(50.0), raw_angle(51.0), [4000, 0, 4004])
    lsn1 = build_packet(0x00, raw_angle(52.0), raw_angle(52.0), [2000])
    out.append(
        (
            "ct_bits_on_ordinary_packet",
            "CT 0x02 on an ordinary packet: no ring start, no frequency, full CT in the "
            "checksum; then an ordinary LSN-1 packet (angle = FSA).",
            ordinary_ct + lsn1,
        )
    )
    norm_a = build_packet(0x00, raw_angle(359.0), raw_angle(359.984375), [480, 480])
    norm_b = build_packet(0x00, raw_angle(1.0), raw_angle(2.0), [32000, 1, 0xFFFF])
    out.append(
        (
            "angle_normalisation",
            "Corrections that carry angles across 360 upwards (d = 120 mm) and below 0 "
            "(d = 8000 mm), and extreme words 1 (0.25 mm) and 0xFFFF.",
            norm_a + norm_b,
        )
    )
    # Several revolutions: a leading partial turn, four ring starts (two with CT frequency).
    stream = bytearray()
    stream += build_packet(0x00, raw_angle(300.0), raw_angle(309.0), [2000 + i for i in range(10)])
    angle = 320.0
    for rev, ct in enumerate((0x79, 0x01, 0x7B, 0x01)):
        stream += build_packet(ct, raw_angle(angle), raw_angle(angle), [0])
        for p in range(3):
            a0 = (angle + 1.0 + 12.0 * p) % 360.0
            words = [4000 + 40 * rev + 4 * p + i for i in range(10)]
            stream += build_packet(0x00, raw_angle(a0), raw_angle((a0 + 9.0) % 360.0), words)
        if rev == 1:
            stream += garbage(rng, 3)
        angle = (angle + 40.0) % 360.0
    out.append(
        (
            "multi_revolution",
            "A partial turn, then four ring starts (6.0 Hz, none, 6.1 Hz, none) with "
            "ordinary packets between them and a little garbage.",
            bytes(stream),
        )
    )
    out.append(
        (
            "pure_garbage",
            "Random bytes with no header: everything skipped, nothing counted as an error.",
            garbage(rng, 64),
        )
    )
    out.append(("empty", "The empty stream: all counters zero.", b""))
    return out


def _round_angle(a: float) -> float:
    return round(a, ANGLE_DECIMALS)


def build_document() -> dict[str, Any]:
    vectors: list[dict[str, Any]] = []
    for name, why, data in vector_inputs():
        res = reference_decode(data)
        check_note_values(name, res)
        vectors.append(
            {
                "name": name,
                "why": why,
                "hex": data.hex(" "),
                "expect": {
                    "packets": res.packets,
                    "samples": [[_round_angle(a), d] for a, d in res.samples],
                    "counters": res.counters,
                },
            }
        )
    return {
        "format": "lidar-ips X2 golden vectors, version 1",
        "generated_by": "tests/vectors/generate.py (do not edit by hand)",
        "angle_decimals": ANGLE_DECIMALS,
        "vectors": vectors,
    }


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def _render(obj: Any, indent: int) -> str:
    """JSON with one sample / packet per line: small enough to diff, easy to read."""
    pad = " " * indent
    inner = " " * (indent + 2)
    if _scalar(obj):
        return json.dumps(obj)
    if isinstance(obj, list):
        if all(_scalar(v) for v in obj):
            return "[" + ", ".join(json.dumps(v) for v in obj) + "]"
        if not obj:
            return "[]"
        return "[\n" + ",\n".join(inner + _render(v, indent + 2) for v in obj) + "\n" + pad + "]"
    if isinstance(obj, dict):
        if all(_scalar(v) for v in obj.values()):
            return (
                "{" + ", ".join(f"{json.dumps(k)}: {json.dumps(v)}" for k, v in obj.items()) + "}"
            )
        items = [f"{inner}{json.dumps(k)}: {_render(v, indent + 2)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    raise TypeError(f"cannot render {type(obj).__name__}")


def render() -> str:
    return _render(build_document(), 0) + "\n"


def main(argv: list[str]) -> int:
    text = render()
    if "--check" in argv:
        same = JSON_PATH.exists() and JSON_PATH.read_text(encoding="utf-8") == text
        print("up to date" if same else f"{JSON_PATH} differs from the generator's output")
        return 0 if same else 1
    JSON_PATH.write_text(text, encoding="utf-8")
    print(f"wrote {JSON_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
