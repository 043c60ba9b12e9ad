"""SN<serial>.conf parsing (both layouts), our JSON, rectification (the sign-convention proof), `oaw zed info`."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from oaworkstation.geometry.camera import project
from oaworkstation.geometry.stereo import CalibrationError, StereoCalibration
from oaworkstation.sensors.zed.calibration import (
    calibration_from_rig,
    factory_calibrations_from_rig,
    format_factory_conf,
    load_calibration,
    parse_factory_conf,
    write_factory_conf,
)
from oaworkstation.sim.rig import FACTORY_INTRINSICS, Rig
from oaworkstation.sim.scenario import PoolScenario

INFO_KEYS = {"resolution", "image_size", "left", "right", "rotation", "translation_m"}
EYE_KEYS = {"fx", "fy", "cx", "cy", "distortion"}

# A hand-written file in the older layout: one TY/TZ, no [MISC], no p1/p2/k3 lines.
OLD_LAYOUT = """
[LEFT_CAM_HD]
cx = 641.5
cy = 361.25
fx = 700.1
fy = 700.3
k1 = -0.17
k2 = 0.027

[RIGHT_CAM_HD]
cx=640.0
cy=359.0
fx=699.5
fy=699.6
k1=-0.171
k2=0.026

[STEREO]
Baseline=119.9
TY=0.5
TZ=-0.25
CV_HD=0.004
RX_HD=-0.002
RZ_HD=0.001
"""


def test_parse_old_layout_single_t_without_misc(tmp_path):
    path = tmp_path / "SN12345.conf"
    path.write_text(OLD_LAYOUT)
    cal = load_calibration(path, "HD")
    assert cal.resolution == "HD" and cal.image_size == (1280, 720)
    assert cal.left.fx == 700.1 and cal.left.cy == 361.25 and cal.right.cx == 640.0
    assert cal.left.distortion == (-0.17, 0.027, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(cal.translation_m, [-0.1199, 0.0005, -0.00025])
    import cv2

    np.testing.assert_allclose(cv2.Rodrigues(cal.rotation)[0].ravel(), [-0.002, 0.004, 0.001], atol=1e-12)
    assert cal.provenance["serial_number"] == 12345 and cal.provenance["medium"] == "air"
    with pytest.raises(CalibrationError, match="LEFT_CAM_VGA"):
        load_calibration(path, "VGA")


@pytest.mark.parametrize("single_t", [False, True])
def test_conf_round_trip_both_layouts(tmp_path, single_t):
    rig = Rig()
    cals = factory_calibrations_from_rig(rig)
    text = format_factory_conf(cals, single_t=single_t, misc=None if single_t else {"Sensor_ID": 1})
    assert ("TY_VGA=" in text) != single_t and ("[MISC]" in text) != single_t
    parsed = parse_factory_conf(text, source=str(tmp_path / "SN28145137.conf"))
    assert set(parsed) == {"2K", "FHD", "HD", "VGA"}
    for res, cal in parsed.items():
        fx, fy, cx, cy, *dist = FACTORY_INTRINSICS[res][0]
        assert (cal.left.fx, cal.left.fy, cal.left.cx, cal.left.cy) == (fx, fy, cx, cy)
        np.testing.assert_allclose(cal.left.distortion, dist)
        np.testing.assert_allclose(cal.rotation, rig.stereo_rotation, atol=1e-10)
        np.testing.assert_allclose(cal.translation_m, rig.stereo_translation_m, atol=1e-12)
        assert cal.for_resolution("VGA") is parsed["VGA"]  # a factory file keeps its own modes


@pytest.mark.parametrize("drop, message", [
    ("fy=", "[LEFT_CAM_HD] missing key 'fy'"),
    ("Baseline=", "[STEREO] missing key 'baseline'"),
    ("CV_HD=", "[STEREO] missing key 'cv_hd'"),
    ("TY=", "[STEREO] missing key 'ty_hd'"),
    ("[STEREO]", "missing"),
])
def test_malformed_conf_names_the_missing_key(tmp_path, drop, message):
    lines = [ln for ln in OLD_LAYOUT.replace(" = ", "=").splitlines() if not ln.startswith(drop)]
    path = tmp_path / "SN1.conf"
    path.write_text("\n".join(lines))
    with pytest.raises(CalibrationError) as err:
        load_calibration(path, "HD")
    assert str(path) in str(err.value) and message in str(err.value)


def test_conf_saved_on_windows(tmp_path):
    path = tmp_path / "SN12345.conf"
    path.write_bytes(("\ufeff" + OLD_LAYOUT.replace("\n", "\r\n")).encode("utf-8"))
    cal = load_calibration(path, "HD")
    assert cal.left.fx == 700.1 and cal.translation_m[0] == pytest.approx(-0.1199)


def test_conf_non_number_and_garbage(tmp_path):
    path = tmp_path / "SN2.conf"
    path.write_text(OLD_LAYOUT.replace("fx = 700.1", "fx = abc"))
    with pytest.raises(CalibrationError, match=r"\[LEFT_CAM_HD\] fx = 'abc' is not a number"):
        load_calibration(path, "HD")
    path.write_text("this is not an ini file\n")
    with pytest.raises(CalibrationError, match="SN2.conf"):
        load_calibration(path)


def test_json_round_trip_and_info_keys(tmp_path):
    cal = calibration_from_rig(Rig(), "VGA")
    cal.rms = {"rms_reprojection_px": 0.42}
    path = cal.save(tmp_path / "calib.json")
    assert not (tmp_path / "calib.json.part").exists()
    data = json.loads(path.read_text())
    assert INFO_KEYS <= set(data) and data["provenance"]["source"] == "simulated ground truth"
    back = load_calibration(path)
    assert back.left == cal.left and back.right == cal.right and back.rms == {"rms_reprojection_px": 0.42}
    np.testing.assert_allclose(back.rotation, cal.rotation)
    info = back.info_dict()
    assert set(info) == INFO_KEYS and set(info["left"]) == EYE_KEYS and set(info["right"]) == EYE_KEYS
    hd = load_calibration(path, "HD")  # scaled (binning) to another mode
    assert hd.image_size == (1280, 720) and hd.left.fx == pytest.approx(cal.left.fx * 1280 / 672)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("rotation"), "missing key 'rotation'"),
    (lambda d: d["left"].pop("fy"), "missing key left.fy"),
    (lambda d: d.update(image_size=[640, 480]), "does not match resolution"),
    (lambda d: d.update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "proper 3x3 rotation"),
    (lambda d: d.update(schema_version=99), "newer"),
    (lambda d: d["right"].update(distortion=[1, 2]), "5 distortion"),
])
def test_bad_json_names_the_key(tmp_path, mutate, message):
    d = calibration_from_rig(Rig(), "VGA").to_dict()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert str(path) in str(err.value) and message in str(err.value)


def _visible_points(scenario: PoolScenario, times, rig: Rig, intr_pair) -> list[np.ndarray]:
    """Coded-target centres seen by both eyes at the given times, in left-camera coordinates."""
    _, centres = scenario.world.coded_target_array()
    out = []
    for t in times:
        world_to_camera = scenario.camera_to_world(t).inverse()
        p_left = world_to_camera.apply(centres)
        p_right = rig.right_from_left.apply(p_left)
        uv_l, uv_r = project(p_left, intr_pair[0]), project(p_right, intr_pair[1])
        w, h = intr_pair[0].size
        ok = np.all(np.isfinite(uv_l), 1) & np.all(np.isfinite(uv_r), 1)
        ok &= (uv_l[:, 0] > 2) & (uv_l[:, 0] < w - 3) & (uv_l[:, 1] > 2) & (uv_l[:, 1] < h - 3)
        ok &= (uv_r[:, 0] > 2) & (uv_r[:, 0] < w - 3) & (uv_r[:, 1] > 2) & (uv_r[:, 1] < h - 3)
        # keep only rays inside the lens model's valid field (the polynomial folds back beyond it)
        for p, intr in ((p_left, intr_pair[0]), (p_right, intr_pair[1])):
            r = np.hypot(p[:, 0], p[:, 1]) / np.where(p[:, 2] > 0, p[:, 2], np.nan)
            ok &= np.nan_to_num(r, nan=9.0) < 0.9 * _fold_radius(intr)
        out.append((uv_l[ok], uv_r[ok], p_left[ok]))
    return out


def _fold_radius(intr) -> float:
    """Normalised radius where the radial distortion r * (1 + k1 r^2 + ...) stops increasing."""
    k1, k2, _, _, k3 = intr.distortion
    r = np.linspace(0.0, 3.0, 3001)
    rd = r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6)
    bad = np.nonzero(np.diff(rd) <= 0)[0]
    return float(r[bad[0]]) if len(bad) else 3.0


def _row_errors(cal: StereoCalibration, pairs) -> np.ndarray:
    errs = []
    maps = cal.rectification_maps()
    for uv_l, uv_r, p_left in pairs:
        rl, rr = cal.rectify_points(uv_l, "left"), cal.rectify_points(uv_r, "right")
        errs.append(rl[:, 1] - rr[:, 1])
        # depth from disparity must be the true depth in the rectified left frame
        depth = maps.projection_left[0, 0] * maps.baseline_m / (rl[:, 0] - rr[:, 0])
        np.testing.assert_allclose(depth, (p_left @ maps.rectify_left.T)[:, 2], rtol=1e-4)
    return np.concatenate(errs)


@pytest.mark.parametrize("resolution", ["VGA", "HD"])
def test_rectified_matches_lie_on_the_same_row(resolution):
    """The convention proof: the simulated rig (x_right = R x_left + T) written as an SN.conf
    and read back gives rectified matching points on one row within 0.5 px, in air (factory
    intrinsics) and in water (our JSON); the opposite conventions do not."""
    scenario = PoolScenario.from_preset("pool-survey", seed=1, duration_s=30)
    rig = scenario.rig
    times = np.linspace(2, 28, 6)
    conf = parse_factory_conf(format_factory_conf(factory_calibrations_from_rig(rig)), "SN28145137.conf")
    cases = [(conf[resolution], rig.factory_intrinsics(resolution)),
             (calibration_from_rig(rig, resolution), rig.underwater_intrinsics(resolution))]
    for cal, intr in cases:
        pairs = _visible_points(scenario, times, rig, intr)
        n = sum(len(p[0]) for p in pairs)
        assert n > 100
        err = _row_errors(cal, pairs)
        assert np.max(np.abs(err)) < 0.5, np.max(np.abs(err))
        assert np.max(np.abs(err)) < 0.05  # exact model: only numerical error remains
        # The other readings of the file put matches off the row: the test can fail.
        wrong_r = StereoCalibration(cal.left, cal.right, cal.rotation.T, cal.translation_m, cal.resolution)
        assert np.max(np.abs(_row_errors_loose(wrong_r, pairs))) > 0.5
        wrong_t = StereoCalibration(cal.left, cal.right, cal.rotation, -cal.translation_m * [1, -1, -1],
                                    cal.resolution)
        with pytest.raises(AssertionError):  # +baseline: rows agree but every depth is negative
            _row_errors(wrong_t, pairs)


def _row_errors_loose(cal, pairs):
    return np.concatenate([cal.rectify_points(l, "left")[:, 1] - cal.rectify_points(r, "right")[:, 1]
                           for l, r, _ in pairs])


def test_rectification_maps_cached_per_resolution():
    cal = calibration_from_rig(Rig(), "VGA")
    a = cal.rectification_maps()
    assert cal.rectification_maps("VGA") is a
    hd = cal.rectification_maps("HD")
    assert hd is not a and hd.image_size == (1280, 720) and a.image_size == (672, 376)
    assert a.left_map[0].shape == (376, 672, 2) and a.baseline_m == pytest.approx(0.120, abs=1e-3)
    img = np.full((376, 672, 3), 128, np.uint8)
    rl, rr = a.rectify(img, img)
    assert rl.shape == img.shape and rr.dtype == np.uint8


def _oaw(*args):
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], capture_output=True, text=True,
                          timeout=60)


def test_oaw_zed_info_conf_and_json(tmp_path):
    rig = Rig()
    conf = write_factory_conf(tmp_path / "SN28145137.conf", factory_calibrations_from_rig(rig))
    js = calibration_from_rig(rig, "HD").save(tmp_path / "uw.json")
    r = _oaw("zed", "info", str(conf), "--resolution", "HD")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert set(info) == INFO_KEYS and set(info["left"]) == EYE_KEYS
    assert info["resolution"] == "HD" and info["image_size"] == [1280, 720]
    assert info["left"]["fx"] == FACTORY_INTRINSICS["HD"][0][0]
    np.testing.assert_allclose(info["translation_m"], rig.stereo_translation_m, atol=1e-12)
    r2 = _oaw("zed", "info", str(js))
    assert r2.returncode == 0, r2.stderr
    info2 = json.loads(r2.stdout)
    assert set(info2) == INFO_KEYS and info2["left"]["fx"] == pytest.approx(529.5 * 1.333)
    bad = tmp_path / "SN3.conf"
    bad.write_text(OLD_LAYOUT.replace("cy = 361.25", ""))
    r3 = _oaw("zed", "info", str(bad), "--resolution", "HD")
    assert r3.returncode == 2 and "missing key 'cy'" in r3.stderr and "SN3.conf" in r3.stderr
    assert _oaw("zed", "info", str(tmp_path / "nope.json")).returncode == 2


def test_example_files_in_calib_load(repo_root):
    calib = repo_root / "oaworkstation" / "resources" / "calib"
    files = sorted(calib.glob("SN*.conf")) + sorted(calib.glob("zed2_*.json"))
    assert len(files) >= 2
    for f in files:
        cal = load_calibration(f)
        assert cal.baseline_m == pytest.approx(0.12, abs=0.005)
