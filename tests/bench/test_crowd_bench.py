"""The crowd case family: which references a revolution had in view, and a smoke run."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_ips.bench.crowd import refs_in_view, report_markdown, run_crowd
from lidar_ips.cli import main
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.sim.crowd import Crowd, Person
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render


def _records(cap: Capture) -> list[PoseRecord]:
    scene = build_scene("paper-room", seed=1)
    engine = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    return engine.feed(batch) + engine.finish()


def test_an_empty_room_has_every_reference_in_view_and_a_body_hides_one() -> None:
    scene = build_scene("paper-room", seed=1)
    traj = parse_path("static:M", scene.site, node_id="cart-1")
    plain = render(scene, "cart-1", traj, 3.0, seed=2)
    seen = refs_in_view(scene, plain, _records(plain))
    assert seen[1:-1] == [3] * (len(seen) - 2)  # the first and last revolutions are partial
    # Someone standing 1 m in front of the node on its line of sight to B (up, y 7647).
    m = scene.site.calibration_point("M")
    b = next(r for r in scene.references if r.id == "B")
    u = np.array([b.x - m.x, b.y - m.y]) / np.hypot(b.x - m.x, b.y - m.y)
    at = np.array([m.x, m.y]) + 1000.0 * u
    still = Person(np.array([0.0, 3.0]), np.array([at, at]))
    blocked = render(scene, "cart-1", traj, 3.0, seed=2, crowd=Crowd((still,)))
    seen = refs_in_view(scene, blocked, _records(blocked))
    assert seen[1:-1] == [2] * (len(seen) - 2)


def test_the_crowd_family_runs_and_reports() -> None:
    scores = run_crowd(1, rooms=("workshop",), sizes=(2,), crowds_per_installation=1)
    s = scores["workshop", 2]
    assert s.revolutions > 50
    assert 0 < s.two_in_view <= s.revolutions and 0 < s.fixed_two_in_view <= s.two_in_view
    assert s.errors and max(s.errors) < 200.0
    text = report_markdown(scores, 1)
    assert "| room | passers-by |" in text and "\n| workshop | 2 | " in text


def test_the_crowd_family_refuses_options_it_does_not_use(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "accuracy", "--crowd", "--variant", "poles"]) == 2
    assert "drop --variant" in capsys.readouterr().err
