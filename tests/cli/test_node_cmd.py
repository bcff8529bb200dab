"""``lidar-ips node stream`` through the real CLI entry point, against the stub gateway."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from lidar_ips.cli import build_parser, main
from lidar_ips.ingest.file_source import write_capture
from lidar_ips.ingest.link import LinkConfig
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render
from stub_gateway import StubGateway, stub_gateways

TOKEN = "tok-cart-1"


@pytest.fixture
def stub_gateway() -> Iterator[type[StubGateway]]:
    with stub_gateways() as make:
        yield make


def capture(tmp_path: Path, seconds: float = 1.0) -> Path:
    scene = build_scene("paper-room", seed=2)
    traj = parse_path("static:M", scene.true_site(), node_id="cart-1")
    path = tmp_path / "m.x2t"
    write_capture(path, render(scene, "cart-1", traj, seconds=seconds, seed=3).records)
    return path


def stream_args(gw: StubGateway, *extra: str, token: str = TOKEN) -> list[str]:
    return ["node", "stream", "--gateway", gw.url, "--node", "cart-1", "--token", token, *extra]


def test_a_capture_is_streamed_and_summarised(
    tmp_path: Path, stub_gateway: type[StubGateway], capsys: pytest.CaptureFixture[str]
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    rc = main(stream_args(gw, str(capture(tmp_path))))
    err = capsys.readouterr().err
    assert rc == 0, err
    link = gw.links["cart-1"]
    assert link.counters.gaps == 0 and link.counters.frames > 0
    assert f"{link.counters.frames} frames" in err
    assert "0 resent, 0 reconnects" in err and "all acknowledged" in err


def test_the_token_can_come_from_the_environment(
    tmp_path: Path,
    stub_gateway: type[StubGateway],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    monkeypatch.setenv("LIDAR_IPS_NODE_TOKEN", TOKEN)
    args = ["node", "stream", "--gateway", gw.url, "--node", "cart-1", str(capture(tmp_path))]
    assert main(args) == 0, capsys.readouterr().err


def test_a_wrong_token_exits_2_with_a_clear_message_and_no_retry(
    tmp_path: Path, stub_gateway: type[StubGateway], capsys: pytest.CaptureFixture[str]
) -> None:
    gw = stub_gateway({"cart-1": TOKEN}).start()
    rc = main(stream_args(gw, str(capture(tmp_path, 0.3)), token="guess"))
    err = capsys.readouterr().err
    assert rc == 2
    assert "error: gateway ws://127.0.0.1" in err
    assert "refused node cart-1: wrong token for node cart-1 (HTTP 403)" in err
    assert "guess" not in err  # a token never goes into a message
    assert gw.handshakes == 1


def test_frames_never_acknowledged_exit_1(
    tmp_path: Path, stub_gateway: type[StubGateway], capsys: pytest.CaptureFixture[str]
) -> None:
    silent = LinkConfig(ack_every_frames=60000, ack_interval_ms=60000)
    gw = stub_gateway({"cart-1": TOKEN}, link_config=silent).start()
    rc = main(stream_args(gw, str(capture(tmp_path, 0.5)), "--final-ack-timeout", "0.2"))
    err = capsys.readouterr().err
    assert rc == 1
    frames = gw.links["cart-1"].counters.frames
    assert frames > 0 and f"{frames} NOT acknowledged" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ((), "give exactly one source"),
        (("a.x2t", "--serial", "/dev/null"), "give exactly one source"),
        (("a.x2t", "--seconds", "0"), "argument --seconds: must be > 0 (s), got 0"),
        (("a.x2t", "--record", "r.x2t"), "--record is for --serial"),
        (("--serial", "/dev/nonexistent-x2", "--realtime"), "--realtime is for captures"),
        (("--serial", "/dev/nonexistent-x2"), "cannot open serial port /dev/nonexistent-x2"),
    ],
)
def test_bad_usage_exits_2_with_a_message(
    extra: tuple[str, ...], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["node", "stream", "--gateway", "ws://127.0.0.1:9", "--node", "n", "--token", "t"]
    assert main([*args, *extra]) == 2
    assert message in capsys.readouterr().err


def test_a_bad_gateway_url_or_missing_token_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = str(capture(tmp_path, 0.3))
    args = ["node", "stream", "--gateway", "http://gw", "--node", "n", "--token", "t", path]
    assert main(args) == 2
    assert "gateway URL must be ws://" in capsys.readouterr().err
    monkeypatch.delenv("LIDAR_IPS_NODE_TOKEN", raising=False)
    assert main(["node", "stream", "--gateway", "ws://gw", "--node", "n", path]) == 2
    assert "no node token" in capsys.readouterr().err


def test_a_missing_capture_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = str(tmp_path / "none.x2t")
    args = ["node", "stream", "--gateway", "ws://127.0.0.1:9", "--node", "n", "--token", "t"]
    assert main([*args, missing]) == 2
    assert f"cannot open capture {missing}: no such file" in capsys.readouterr().err


def test_node_without_an_action_prints_its_help_and_exits_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["node"]) == 2
    assert "stream" in capsys.readouterr().err


def test_node_is_a_command_with_sub_actions() -> None:
    parser = build_parser()
    args = parser.parse_args(["node", "stream", "--gateway", "ws://g", "--node", "n", "f.x2t"])
    assert args.command == "node" and args.node_action == "stream"
    assert args.realtime is False and args.seconds is None
