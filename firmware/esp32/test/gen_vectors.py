"""Compile the golden vectors into a C++ header for the firmware tests (host and rv32).

Reads tests/vectors/x2_vectors.json and tests/vectors/node_frames.json, the same files the
Python tests read, and writes golden_vectors.h at build time (CMake reruns this when either
file changes), so the firmware tests can never drift from a hand-made copy.

Usage: python3 gen_vectors.py X2_VECTORS.json NODE_FRAMES.json OUT.h
"""

from __future__ import annotations

import json
import sys
from typing import Any


def _bytes(name: str, hex_text: str) -> str:
    data = bytes.fromhex(hex_text)
    body = ", ".join(f"0x{b:02x}" for b in data) or "0"
    return f"static const uint8_t {name}[] = {{{body}}};\n"


def _c_string(text: str) -> str:
    return json.dumps(text)  # ASCII-only JSON strings are valid C string literals


def main(x2_path: str, node_path: str, out_path: str) -> None:
    x2: dict[str, Any] = json.load(open(x2_path, encoding="utf-8"))
    node: dict[str, Any] = json.load(open(node_path, encoding="utf-8"))
    out = [
        "// GENERATED at build time by firmware/esp32/test/gen_vectors.py from\n",
        "// tests/vectors/x2_vectors.json and tests/vectors/node_frames.json. Do not edit.\n",
        "#pragma once\n#include <stddef.h>\n#include <stdint.h>\n\nnamespace golden {\n\n",
        "struct X2Packet { uint32_t offset; uint8_t lsn; bool ring_start; };\n",
        "struct X2Vector { const char* name; const uint8_t* bytes; size_t len;\n"
        "  const X2Packet* packets; size_t n_packets; uint32_t dropped; };\n",
        "enum Kind { kData, kDataCompact, kStatus, kHello, kWelcome, kAck, kError };\n",
        "struct NodeFrame { const char* name; Kind kind; const uint8_t* bytes; size_t len;\n"
        "  const uint8_t* payload; size_t payload_len; uint64_t f[16]; const char* text; };\n",
        "struct BadGatewayFrame { const char* name; const uint8_t* bytes; size_t len;"
        " uint16_t code; };\n\n",
    ]
    rows = []
    for i, v in enumerate(x2["vectors"]):
        e = v["expect"]
        c = e["counters"]
        out.append(_bytes(f"x2_bytes_{i}", v["hex"]))
        pk = ", ".join(
            f"{{{p['offset']}u, {p['lsn']}, {str(p['ring_start']).lower()}}}" for p in e["packets"]
        )
        out.append(f"static const X2Packet x2_packets_{i}[] = {{{pk or '{0, 0, false}'}}};\n")
        dropped = c["checksum_errors"] + c["lsn_errors"] + c["checkbit_errors"]
        n = len(bytes.fromhex(v["hex"]))
        rows.append(
            f"  {{{_c_string(v['name'])}, x2_bytes_{i}, {n}, x2_packets_{i}, "
            f"{len(e['packets'])}, {dropped}}},\n"
        )
    out.append("static const X2Vector kX2Vectors[] = {\n" + "".join(rows) + "};\n\n")

    order = {
        "DATA": ("kData", ["seq", "node_clock_us", "packet_count", "dropped_packets",
                           "uart_errors", "flags"]),
        "DATA_COMPACT": ("kDataCompact", ["seq", "node_clock_us", "dropped_packets",
                                          "uart_errors", "flags"]),
        "STATUS": ("kStatus", ["node_clock_us", "uptime_s", "free_heap_bytes",
                               "min_free_heap_bytes", "uart_overruns", "uart_errors",
                               "dropped_packets", "ring_dropped_frames", "reconnects",
                               "ring_frames", "scan_freq_centihz", "motor_duty_permille",
                               "rssi_dbm", "reset_reason"]),
        "HELLO": ("kHello", ["boot_id", "oldest_seq", "next_seq"]),
        "WELCOME": ("kWelcome", ["boot_id", "resume_seq", "max_frame_bytes", "ack_every_frames",
                                 "ack_interval_ms", "status_interval_s"]),
        "ACK": ("kAck", ["boot_id", "next_seq"]),
        "ERROR": ("kError", ["code", "seq"]),
    }
    # The firmware writes messages of the file's protocol minor (what the encoder is tested
    # on); it decodes gateway messages of any minor.
    minor = int(node["protocol"].split(".")[1])
    good, bad = [], []
    for i, v in enumerate(node["vectors"]):
        e = v["expect"]
        if "error" in e:
            if v["direction"] == "gateway_to_node":
                out.append(_bytes(f"bad_{i}", v["hex"]))
                n = len(bytes.fromhex(v["hex"]))
                bad.append(f"  {{{_c_string(v['name'])}, bad_{i}, {n}, {e['code']}}},\n")
            continue
        f = e["fields"]
        if v["direction"] == "node_to_gateway" and f.get("minor", minor) != minor:
            continue  # another minor's frame: this encoder writes the file's minor only
        kind, names = order[e["type"]]
        out.append(_bytes(f"good_{i}", v["hex"]))
        payload = e.get("payload_hex", "")
        out.append(_bytes(f"payload_{i}", payload))
        values = ", ".join(f"{int(f[n]) & 0xFFFFFFFFFFFFFFFF}ull" for n in names)
        text = f.get("firmware_version", f.get("reason", ""))
        good.append(
            f"  {{{_c_string(v['name'])}, {kind}, good_{i}, {len(bytes.fromhex(v['hex']))}, "
            f"payload_{i}, {len(bytes.fromhex(payload))}, {{{values}}}, {_c_string(text)}}},\n"
        )
    out.append("static const NodeFrame kNodeFrames[] = {\n" + "".join(good) + "};\n")
    out.append("static const BadGatewayFrame kBadGatewayFrames[] = {\n" + "".join(bad) + "};\n")
    out.append("\n}  // namespace golden\n")
    with open(out_path, "w", encoding="utf-8") as fh:
        fh.write("".join(out))


if __name__ == "__main__":
    main(*sys.argv[1:4])
