"""The X2 emulator, checked through our own decoder against the scene's truth."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from lidar_ips.core.capture import decode_records
from lidar_ips.core.geometry import distance_to_surfaces, sensor_to_room
from lidar_ips.core.site import NodeConfig, ReferencePoint, Site
from lidar_ips.core.x2 import (
    MAX_LSN,
    PacketBatch,
    RevolutionAssembler,
    StreamDecoder,
    decode_bytes,
    raw_to_angle_deg,
)
from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import Scene, make_scene
from lidar_ips.sim.scenes import paper_room
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import (
    DEFAULT_RING_START_DEG,
    SCAN_RESPONSE_FRAME,
    Capture,
    X2Config,
    X2Emulator,
    render,
)

F64 = npt.NDArray[np.float64]
QUANTISATION_MM = 0.125  # half of the 0.25 mm step


@dataclass
class Decoded:
    batch: PacketBatch
    angle: F64
    dist: F64
    t: F64
    stats: object


def _decode(cap: Capture) -> Decoded:
    """Feed the records to the streaming decoder the way the gateway does."""
    dec = StreamDecoder()
    parts = [dec.feed(p, t) for t, p in cap.records]
    parts.append(dec.finish())
    b = PacketBatch.concat(parts)
    ordinary = ~b.ring_start[b.packet]
    return Decoded(b, b.angle_deg[ordinary], b.distance_mm[ordinary], b.t_s[ordinary], dec.stats)


def _ideal(variant: str = "nominal", seed: int = 1) -> Scene:
    return paper_room(seed=seed, variant=variant, error_model=ErrorModel.ideal())


def _surface_error(scene: Scene, cap: Capture, d: Decoded) -> F64:
    """Distance (mm) of each decoded return, placed with the TRUE pose, to the true surfaces."""
    tr = cap.truth
    v = d.dist > 0
    pts = sensor_to_room(d.angle[v], d.dist[v], tr.x_mm[v], tr.y_mm[v], tr.heading_deg[v])
    return distance_to_surfaces(pts, scene.geometry.segments, scene.geometry.circles)


# --------------------------------------------------------------------------- timing


def test_decoded_sample_times_are_the_true_acquisition_times() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 3.0, seed=2)
    d = _decode(cap)
    assert d.t.size == cap.truth.n == 9000
    np.testing.assert_allclose(d.t, cap.truth.t_s, atol=1e-6)  # record stamps are whole us
    np.testing.assert_array_equal(cap.truth.k, np.arange(9000))
    np.testing.assert_allclose(cap.truth.t_s, np.arange(9000) / 3000.0)


def test_record_jitter_shifts_decoded_times_by_about_a_millisecond() -> None:
    scene = paper_room(seed=1)
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 4.0, seed=2)
    d = _decode(cap)
    err = d.t - cap.truth.t_s
    assert np.std(err) == pytest.approx(1e-3, rel=0.25)
    assert np.max(np.abs(err)) < 6e-3
    # Within one record the spacing stays exactly 1 / 3000 s.
    starts = np.array([t for t, _ in cap.records])
    assert np.all(np.diff(starts) > 0)
    periods = np.diff(starts) / 1e6
    assert np.median(periods) == pytest.approx(0.03, abs=0.005)


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize(
    ("variant", "path"),
    [
        ("nominal", "static:M"),
        ("nominal", "line:N,L,G,H;gait"),
        ("flush", "line:H,I;speed=1400"),
        ("poles+e-left", "line:D,N"),
        ("nominal", "turn:J;rate=90"),
    ],
)
def test_decoded_returns_land_on_the_true_surfaces(variant: str, path: str) -> None:
    """With the error model off, our decoder recovers the geometry to quantisation."""
    scene = _ideal(variant)
    traj = parse_path(path, scene.true_site())
    cap = render(scene, "cart-1", traj, 2.5, seed=5)
    d = _decode(cap)
    err = _surface_error(scene, cap, d)
    assert err.size > 0.99 * cap.truth.n  # no dropouts in the ideal model
    assert float(err.max()) < 0.5 + QUANTISATION_MM
    assert float(np.median(err)) < QUANTISATION_MM
    tr = cap.truth
    v = d.dist > 0
    np.testing.assert_allclose(d.dist[v], tr.range_true_mm[v], atol=QUANTISATION_MM + 1e-9)
    np.testing.assert_array_equal(np.round(4 * d.dist).astype(np.uint16), tr.si)
    # Beam angle: the decoder's corrected angle equals the true beam direction.
    da = (d.angle[v] - tr.beam_deg[v] + 180.0) % 360.0 - 180.0
    assert float(np.max(np.abs(da))) < 1e-3


def test_walking_moves_the_sensor_within_a_revolution() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("line:N,L", scene.true_site()), 1.0, seed=1)
    tr = cap.truth
    step = np.hypot(np.diff(tr.x_mm), np.diff(tr.y_mm))
    np.testing.assert_allclose(step, 1400.0 / 3000.0, rtol=1e-9)
    # A static-pose decoding would be off by up to a revolution of motion (~233 mm).
    d = _decode(cap)
    v = d.dist > 0
    frozen = sensor_to_room(d.angle[v], d.dist[v], tr.x_mm[0], tr.y_mm[0], tr.heading_deg[0])
    geo = scene.geometry
    assert float(distance_to_surfaces(frozen, geo.segments, geo.circles).max()) > 100.0


def test_all_three_references_are_seen_every_revolution() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 2.0, seed=3)
    geo = scene.geometry
    hits = np.bincount(cap.truth.surface[cap.truth.surface >= 0], minlength=len(geo.surface_ids))
    revs = 2.0 * 6.0
    for i, ref in enumerate(scene.references):
        # A 160 mm plate at 3-5 m spans 2-3 samples per revolution.
        assert hits[i] >= 1.5 * revs, ref.id


# --------------------------------------------------------------------------- packets, revolutions


def test_packets_follow_the_x2_layout() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 3.0, seed=4)
    d = _decode(cap)
    b = d.batch
    assert b.lsn.max() <= MAX_LSN
    rings = b.ring_start
    assert np.all(b.lsn[rings] == 1)
    assert np.all(b.distance_mm[b.first_sample[rings]] == 0)
    np.testing.assert_allclose(b.fsa_deg[rings], DEFAULT_RING_START_DEG, atol=1 / 128)
    # Packets are full except the last of a revolution (and the capture's ends).
    ordinary = ~rings
    next_is_ring = np.append(rings[1:], True)
    assert np.all(b.lsn[ordinary & ~next_is_ring][1:] == MAX_LSN)
    stats = d.stats
    assert stats.checksum_errors == stats.bytes_skipped == stats.wrap_anomalies == 0  # type: ignore[attr-defined]
    assert cap.counts.ring_starts == int(rings.sum())


def test_revolutions_turn_at_about_6_hz_and_ct_reports_the_previous_one() -> None:
    scene = paper_room(seed=1)
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 6.0, seed=8)
    batch = _decode(cap).batch
    asm = RevolutionAssembler()
    revs = asm.push(batch) + asm.finish()
    complete = [r for r in revs if r.complete]
    assert len(complete) >= 34
    measured = np.array([r.measured_freq_hz for r in complete])
    # 1 ms record jitter moves a 167 ms revolution by ~0.6 %; the motor wanders 0.3 %.
    assert np.mean(measured) == pytest.approx(6.0, abs=0.02)
    assert np.all(np.abs(measured - 6.0) < 0.25)
    # CT bits 7..1 carry the true previous-revolution rate in 0.1 Hz steps.
    true_prev = cap.ring_starts.freq_hz
    np.testing.assert_allclose(true_prev, 6.0, atol=0.1)
    np.testing.assert_allclose(batch.freq_hz[batch.ring_start], np.round(true_prev * 10) / 10)
    # ~500 samples per revolution at 6 Hz
    assert np.median([r.t_s.size for r in complete]) == pytest.approx(500, abs=5)


def test_ct_frequency_can_be_switched_off_and_the_motor_rate_set() -> None:
    scene = _ideal()
    traj = parse_path("static:M", scene.true_site())
    cap = render(scene, "cart-1", traj, 2.0, seed=1, config=X2Config(ct_frequency=False))
    b = _decode(cap).batch
    assert np.all(b.ct[b.ring_start] == 1)
    assert np.all(np.isnan(b.freq_hz))
    fast = render(scene, "cart-1", traj, 2.0, seed=1, config=X2Config(motor_hz=8.0))
    assert fast.counts.ring_starts == pytest.approx(16, abs=1)
    with pytest.raises(SceneError, match="motor_hz"):
        render(scene, "cart-1", traj, 1.0, config=X2Config(motor_hz=20.0))


# --------------------------------------------------------------------------- stream hygiene


def test_garbage_and_power_on_frames_are_skipped_and_counted() -> None:
    scene = paper_room(seed=1)
    traj = parse_path("static:M", scene.true_site())
    clean = render(scene, "cart-1", traj, 3.0, seed=6)
    dirty = render(
        scene, "cart-1", traj, 3.0, seed=6, config=X2Config(garbage_rate=0.2, power_on_frames=True)
    )
    assert dirty.counts.garbage_bytes > 100
    assert dirty.records[0][1].startswith(bytes.fromhex("a55a1400000004"))
    assert SCAN_RESPONSE_FRAME in dirty.records[0][1][:40]
    batch, stats = decode_bytes(dirty.raw_bytes())
    assert stats.bytes_skipped == dirty.counts.garbage_bytes + dirty.counts.power_on_bytes
    assert stats.info_frames == 2
    assert stats.packets == dirty.counts.packets
    # Garbage has its own random stream: the samples themselves are unchanged.
    clean_batch, _ = decode_bytes(clean.raw_bytes())
    np.testing.assert_array_equal(batch.distance_mm, clean_batch.distance_mm)
    np.testing.assert_array_equal(batch.angle_deg, clean_batch.angle_deg)


def test_capture_is_a_valid_x2t_file() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 1.0, seed=1)
    records = list(decode_records(cap.x2t_bytes()))
    assert [(r.t_us, r.payload) for r in records] == cap.records
    assert all(p.startswith(b"\xaa\x55") for _, p in cap.records)
    assert cap.records[0][0] == 0


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_and_different_seed_different_bytes() -> None:
    scene = paper_room(seed=3)
    traj = parse_path("line:N,L;gait", scene.true_site())
    a = render(scene, "cart-1", traj, 2.0, seed=11)
    b = render(scene, "cart-1", traj, 2.0, seed=11)
    c = render(scene, "cart-1", traj, 2.0, seed=12)
    assert a.records == b.records
    assert a.raw_bytes() != c.raw_bytes()
    np.testing.assert_array_equal(a.truth.range_mm, b.truth.range_mm)


def test_incremental_records_equal_the_rendered_capture() -> None:
    scene = paper_room(seed=3)
    traj = parse_path("loop:N,L,G,H;dwell=0.5", scene.true_site())
    cfg = X2Config(garbage_rate=0.05)
    cap = render(scene, "cart-1", traj, 3.5, seed=4, config=cfg)
    emu = X2Emulator(scene, "cart-1", traj, 4, cfg)
    assert list(emu.records(3.5)) == cap.records
    # An endless stream starts with the same records.
    endless = X2Emulator(scene, "cart-1", traj, 4, cfg).records(None)
    head = [next(endless) for _ in range(50)]
    assert head == cap.records[:50]


def test_packetisation_does_not_depend_on_the_generation_block() -> None:
    """Without randomness the byte stream is a pure function of time, however it is cut."""
    scene = _ideal()
    traj = parse_path("line:N,L", scene.true_site())
    a = render(scene, "cart-1", traj, 2.0, seed=9)
    b = render(scene, "cart-1", traj, 2.0, seed=9, config=X2Config(block_samples=777))
    assert a.raw_bytes() == b.raw_bytes()
    assert [t for t, _ in a.records] == [t for t, _ in b.records]


# --------------------------------------------------------------------------- error model


def test_nominal_errors_have_the_documented_size() -> None:
    scene = paper_room(seed=2)
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 10.0, seed=3)
    tr = cap.truth
    em = scene.error_model
    hit = tr.surface >= 0
    valid = tr.si > 0
    assert 1 - valid.mean() == pytest.approx(em.dropout_rate, abs=0.002)
    assert tr.outlier.mean() == pytest.approx(em.outlier_rate, abs=0.003)
    good = valid & ~tr.outlier & hit
    geo = scene.geometry
    scale = scene.range_scale["cart-1"]
    resid = tr.range_mm[good] - tr.range_true_mm[good] * (1 + scale)
    resid -= geo.surface_bias_mm[tr.surface[good]]
    rough = geo.surface_rough[tr.surface[good]]
    resid[rough] -= em.incidence_bias(tr.incidence_rad[good][rough])
    z = resid / em.sigma_mm(tr.range_true_mm[good])
    assert np.mean(z) == pytest.approx(0.0, abs=0.03)
    assert np.std(z) == pytest.approx(1.0, rel=0.03)
    # The rough reference C ranges long by its drawn bias.
    c = scene.geometry.surface_index("C")
    on_c = good & (tr.surface == c)
    long = np.median(tr.range_mm[on_c] - tr.range_true_mm[on_c] * (1 + scale))
    assert long == pytest.approx(scene.reference("C").bias_mm, abs=6.0)
    assert 20.0 <= scene.reference("C").bias_mm <= 60.0


def test_returns_beyond_the_range_limits_are_zero() -> None:
    big = Site(
        name="hall",
        reference_points=(ReferencePoint("P", 100.0, 0.0, "pole", radius_mm=20.0),),
        outline=((-15000, -15000), (15000, -15000), (15000, 15000), (-15000, 15000)),
        nodes=(NodeConfig("n1", heading_deg=0.0),),
    )
    scene = make_scene(big, error_model=ErrorModel.ideal())
    cap = render(scene, "n1", parse_path("static:0,0", big), 1.0)
    tr = cap.truth
    near_pole = tr.surface == 0
    # The pole 80 mm away is inside 120 mm, the walls beyond 10 m: nothing comes back.
    assert near_pole.any()
    assert np.all(tr.si == 0)
    d = _decode(cap)
    assert np.all(d.dist == 0)


def test_unknown_node_and_bad_durations_are_scene_errors() -> None:
    scene = _ideal()
    traj = parse_path("static:M", scene.true_site())
    with pytest.raises(SceneError, match="no node 'cart-2'"):
        render(scene, "cart-2", traj, 1.0)
    with pytest.raises(SceneError, match="seconds"):
        render(scene, "cart-1", traj, -1.0)
    with pytest.raises(SceneError, match="garbage"):
        X2Emulator(scene, "cart-1", traj, 0, X2Config(garbage_rate=2.0))


def test_raw_angle_fields_are_the_mechanical_angle() -> None:
    scene = _ideal()
    cap = render(scene, "cart-1", parse_path("static:M", scene.true_site()), 1.0, seed=2)
    first = cap.records[0][1]
    # The first packet's FSA is phi(0) quantised to 1/64 deg.
    fsa = raw_to_angle_deg(int.from_bytes(first[4:6], "little"))
    assert fsa == pytest.approx(cap.motor.angle_deg(0.0) % 360.0, abs=1 / 128 + 1e-12)
    assert math.isclose(cap.truth.first_level_deg[0], fsa)


def test_the_emulator_counts_what_the_decoder_counts() -> None:
    # One definition for every command (docs/protocol-x2.md, "Counters"): packets and samples
    # include the ring-start packets and their one sample each, so `sim` and `decode` report
    # the same figures for the same file (they differed by the 60 ring starts of 10 s).
    scene = paper_room(seed=1)
    traj = parse_path("static:M", scene.true_site())
    cap = render(scene, "cart-1", traj, 2.0, seed=2, config=X2Config(garbage_rate=0.05))
    _, stats = decode_bytes(cap.raw_bytes())
    assert cap.counts.ring_starts > 5
    assert (stats.packets, stats.ring_starts, stats.samples) == (
        cap.counts.packets,
        cap.counts.ring_starts,
        cap.counts.samples,
    )
    assert stats.bytes_skipped == cap.counts.garbage_bytes
