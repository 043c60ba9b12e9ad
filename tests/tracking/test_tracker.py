"""The multi-target tracker and guidance on synthetic detections with known truth."""

from __future__ import annotations

import math

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.transforms import Transform
from oaworkstation.tracking.guidance import elevation_arc_pixels, guidance_to, select_track
from oaworkstation.tracking.tracker import FieldOfView, MultiTargetTracker, TrackerConfig, place_detections


def sonar_pose(x, y, heading_deg):
    """Sonar S (X right, Y forward, Z up) level, looking along heading (clockwise from North)."""
    h = math.radians(heading_deg)
    # world (ENU) columns of S's axes
    fwd = np.array([math.sin(h), math.cos(h), 0.0])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    return Transform(np.column_stack([right, fwd, [0.0, 0.0, 1.0]]), np.array([x, y, 0.0]))


def observe(points_world, pose, rng, sigma_r=0.02, sigma_b_deg=0.3):
    q = pose.inverse().apply(np.atleast_2d(points_world))
    r = np.linalg.norm(q[:, :2], axis=1) + rng.normal(0, sigma_r, len(q))
    b = np.degrees(np.arctan2(q[:, 0], q[:, 1])) + rng.normal(0, sigma_b_deg, len(q))
    return r, b


def test_static_targets_keep_their_ids_clutter_stays_tentative_and_moving_target_is_followed():
    rng = np.random.default_rng(0)
    cfg = TrackerConfig()
    trk = MultiTargetTracker(cfg)
    static = np.array([[0.0, 20.0, 0.0], [4.0, 15.0, 0.0]])
    ids = {0: set(), 1: set(), 2: set()}
    errors = []
    for k in range(300):
        t = k * 0.1
        pose = sonar_pose(0.0, 0.3 * t, 0.0)  # approaching at 0.3 m/s
        diver = np.array([[-6.0 + 0.4 * t, 12.0, 0.0]])  # crossing at 0.4 m/s
        pts = np.vstack([static, diver])
        seen = rng.random(3) < 0.9  # Pd 0.9
        r, b = observe(pts[seen], pose, rng)
        # clutter: 3 false alarms a ping anywhere in the fan
        rc = rng.uniform(1.0, 30.0, 3)
        bc = rng.uniform(-60.0, 60.0, 3)
        rr, bb = np.r_[r, rc], np.r_[b, bc]
        meas = place_detections(rr, bb, np.full(rr.size, 0.1), np.full(rr.size, 20.0), 0.04, pose, cfg)
        fov = FieldOfView(pose, 0.5, 40.0, -65.0, 65.0)
        tracks = trk.step(t, meas, fov)
        for i, p in enumerate(pts):
            near = [(np.hypot(*(tr.x[:2] - p[:2])), tr) for tr in tracks if tr.confirmed]
            if near:
                d, tr = min(near, key=lambda c: c[0])
                if d < 1.0:
                    ids[i].add(tr.id)
                    if i < 2 and k > 50:
                        errors.append(d)
    assert ids[0] and ids[1] and ids[2]
    assert len(ids[0]) == 1 and len(ids[1]) == 1, ids  # no id switch on the static targets
    assert len(ids[2]) <= 2, ids
    assert np.sqrt(np.mean(np.square(errors))) < 0.15
    confirmed = {tr.id for tr in trk.tracks if tr.confirmed} | {tr.id for tr in trk.deleted if tr.confirmed}
    assert len(confirmed - ids[0] - ids[1] - ids[2]) <= 1  # clutter hardly ever confirms


def test_out_of_view_track_coasts_and_is_found_again_with_its_id():
    rng = np.random.default_rng(1)
    cfg = TrackerConfig()
    trk = MultiTargetTracker(cfg)
    target = np.array([[2.0, 12.0, 0.0]])
    first_id = None
    for k in range(400):
        t = k * 0.1
        heading = 0.0 if (t < 10 or t > 25) else 120.0  # the vehicle looks away for 15 s
        pose = sonar_pose(0.0, 0.0, heading)
        fov = FieldOfView(pose, 0.5, 40.0, -65.0, 65.0)
        inside = fov.contains(target)[0]
        if inside:
            r, b = observe(target, pose, rng)
        else:
            r, b = np.zeros(0), np.zeros(0)
        meas = place_detections(r, b, np.full(r.size, 0.1), np.full(r.size, 20.0), 0.04, pose, cfg)
        trk.step(t, meas, fov)
        conf = [tr for tr in trk.tracks if tr.confirmed]
        if t == 9.0:
            assert len(conf) == 1
            first_id = conf[0].id
    conf = [tr for tr in trk.tracks if tr.confirmed]
    assert len(conf) == 1 and conf[0].id == first_id


def test_guidance_figures_and_elevation_arc():
    cfg = TrackerConfig()
    trk = MultiTargetTracker(cfg)
    pose = sonar_pose(0.0, 0.0, 90.0)  # looking East
    for k in range(20):
        meas = place_detections(np.array([10.0]), np.array([5.0]), np.array([0.1]), np.array([20.0]), 0.01, pose, cfg)
        trk.step(k * 0.1, meas, FieldOfView(pose, 0.5, 40.0, -65.0, 65.0))
    tr = select_track(trk.tracks, pose.translation)
    assert tr is not None and tr.confirmed
    g = guidance_to(tr, pose, heading_deg=90.0, vehicle_velocity_world=np.array([0.5, 0.0, 0.0]))
    assert abs(g.range_m - 10.0) < 0.05
    assert abs(g.bearing_deg - 5.0) < 0.2  # starboard of the heading
    assert abs(g.closing_m_s - 0.5 * math.cos(math.radians(5.0))) < 0.05
    assert abs(g.time_to_arrival_s - 10.0 / g.closing_m_s) < 0.5
    assert not g.in_optical_range
    # the hand-off arc: sonar 10 cm above a camera looking the same way (OpenCV: x right, y down, z fwd)
    sonar_to_camera = Transform(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), np.array([0.0, -0.1, 0.0]))
    intr = CameraIntrinsics(350.0, 350.0, 336.0, 188.0, 672, 376, (0.0, 0.0, 0.0, 0.0, 0.0))
    px = elevation_arc_pixels(1.8, 0.0, sonar_to_camera, intr, 20.0, n=11)
    assert px.shape == (11, 2)
    assert np.allclose(px[:, 0], 336.0, atol=1e-6)  # straight ahead: a vertical line through the centre
    assert px[0, 1] > px[-1, 1]  # lowest elevation lowest in the image (y down)


def run_single_echo(pd, n=200, seed=0, snr=None, cfg=None):
    """One static point seen with probability ``pd`` per ping from a still sonar; the tracks' states."""
    rng = np.random.default_rng(seed)
    cfg = cfg or TrackerConfig()
    trk = MultiTargetTracker(cfg)
    pose = sonar_pose(0.0, 0.0, 0.0)
    fov = FieldOfView(pose, 0.5, 40.0, -65.0, 65.0)
    confirmed = set()
    for k in range(n):
        seen = rng.random() < pd
        r, b = observe(np.array([[2.0, 12.0, 0.0]]), pose, rng)
        r, b = (r, b) if seen else (r[:0], b[:0])
        meas = place_detections(r, b, np.full(r.size, 0.1), np.full(r.size, 15.0 if snr is None else snr), 0.04,
                                pose, cfg)
        confirmed |= {t.id for t in trk.step(k * 0.1, meas, fov) if t.confirmed}
    return confirmed


def test_a_steady_echo_is_confirmed_an_intermittent_one_is_not():
    # sliding 6-of-8 alone would confirm an echo seen on 60 % of the pings within a few seconds;
    # the sequential test asks for a consistent echo
    assert len(run_single_echo(1.0, n=30)) == 1
    assert len(run_single_echo(0.95, n=100)) == 1
    for seed in range(5):
        assert run_single_echo(0.6, n=300, seed=seed) == set(), seed


def test_the_sprt_thresholds_and_the_clutter_weighting():
    cfg = TrackerConfig()
    assert math.isclose(cfg.confirm_score, math.log(0.95 / 1e-3))
    # a steady echo needs ceil(A / ln(0.9 / 0.6)) hits in open water
    assert math.ceil(cfg.confirm_score / float(cfg.hit_score(0.0))) == 17
    # where other detections keep falling in the gate a hit is worth less; a miss as much as ever
    assert float(cfg.hit_score(1.0)) < 0.5 * float(cfg.hit_score(0.0))
    assert math.isclose(cfg.miss_score, math.log(0.1 / 0.4))


def test_a_coasting_track_stays_where_its_object_was():
    """Out of view, a static target's track neither runs off at its last velocity nor widens without bound."""
    rng = np.random.default_rng(3)
    cfg = TrackerConfig()
    trk = MultiTargetTracker(cfg)
    target = np.array([[3.0, 10.0, 0.0]])
    for k in range(400):
        t = k * 0.1
        heading = 0.0 if t < 10 else 120.0  # the vehicle turns away at 10 s: the target leaves the fan
        pose = sonar_pose(0.0, 0.0, heading)
        r, b = observe(target, pose, rng)
        if t >= 10:
            r, b = r[:0], b[:0]
        meas = place_detections(r, b, np.full(r.size, 0.1), np.full(r.size, 20.0), 0.04, pose, cfg)
        tracks = trk.step(t, meas, FieldOfView(pose, 0.5, 40.0, -65.0, 65.0))
    (tr,) = [t for t in tracks if t.confirmed]
    assert np.hypot(*(tr.x[:2] - target[0, :2])) < 0.3
    assert np.hypot(*tr.x[2:4]) < 0.02
    assert tr.sigma_xy_m < 1.5


def test_a_much_weaker_detection_does_not_update_a_strong_track():
    cfg = TrackerConfig()
    trk = MultiTargetTracker(cfg)
    pose = sonar_pose(0.0, 0.0, 0.0)
    fov = FieldOfView(pose, 0.5, 40.0, -65.0, 65.0)
    for k in range(30):
        meas = place_detections(np.array([12.0]), np.array([0.0]), np.array([0.1]), np.array([25.0]), 0.04, pose,
                                cfg)
        trk.step(k * 0.1, meas, fov)
    (tr,) = trk.tracks
    # a speckle spot 20 cm off, 12 dB weaker: clutter beside the track, not its echo
    meas = place_detections(np.array([12.2]), np.array([0.0]), np.array([0.02]), np.array([13.0]), 0.04, pose, cfg)
    trk.step(3.0, meas, fov)
    assert not tr.updated and abs(tr.x[1] - 12.0) < 0.02
    trk.forget_amplitudes()  # a range change: the next echo sets the reference again
    trk.step(3.1, meas, fov)
    assert tr.updated
