"""The load benchmark's replay gives each simulated node its own sequence numbers and clock
stamps: in both frame kinds, without touching the payload (a wrong offset once overwrote
the first packet of every DATA_COMPACT frame, and the gateway saw no revolution)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from lidar_ips.core.x2 import encode_packet
from lidar_ips.protocol import DataFrame, decode_node_message

ROOT = Path(__file__).parents[1]


def _load() -> object:
    spec = importlib.util.spec_from_file_location("load_benchmark", ROOT / "benchmarks/load.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("compact", [False, True])
def test_restamp_sets_seq_and_clock_and_keeps_the_payload(compact: bool) -> None:
    load = _load()
    payload = encode_packet(1, 3, 7, [100, 200]) + encode_packet(0, 9, 11, [300] * 5)
    frame = DataFrame(5, 1_000, 2, payload, uart_errors=int(compact), compact=compact).encode()
    out = load.restamp(frame, 77, 0x0000_0012_3456_789A)  # type: ignore[attr-defined]
    got = decode_node_message(out)
    assert isinstance(got, DataFrame) and got.compact == compact
    assert (got.seq, got.node_clock_us, got.payload) == (77, 0x0000_0012_3456_789A, payload)
