"""Camera backends: UVC on a side-by-side MJPG video file, session playback, capture thread, validation."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from oaworkstation.live.cameras import open_camera
from oaworkstation.recording.stereo_session import StereoSessionReader, StereoSessionWriter
from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.capture import CaptureThread
from oaworkstation.sensors.zed.exif import build_metadata
from oaworkstation.sensors.zed.sdk import sdk_available
from oaworkstation.sensors.zed.types import CameraError, EndOfStream, StereoFrame
from oaworkstation.sensors.zed.uvc import split_side_by_side
from oaworkstation.timebase import Stamp


def _side_by_side_video(path: Path, n: int = 12, w: int = 672, h: int = 376, fps: float = 30) -> list[np.ndarray]:
    """An MJPG .avi whose left half shows frame number k as a bar at x = 20 k, right half shifted."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (2 * w, h))
    assert writer.isOpened()
    frames = []
    for k in range(n):
        img = np.full((h, 2 * w, 3), 40, np.uint8)
        img[:, 20 * k + 10:20 * k + 30] = (255, 255, 255)  # left eye: bar
        img[:, w + 20 * k:w + 20 * k + 20] = (0, 0, 255)  # right eye: red bar 10 px further left
        writer.write(img)
        frames.append(img)
    writer.release()
    return frames


def test_split_side_by_side():
    img = np.zeros((4, 10, 3), np.uint8)
    img[:, 5:] = 1
    left, right = split_side_by_side(img)
    assert left.shape == right.shape == (4, 5, 3) and left.max() == 0 and right.min() == 1
    with pytest.raises(CameraError):
        split_side_by_side(np.zeros((4, 9, 3), np.uint8))


def test_uvc_on_side_by_side_file(tmp_path):
    path = tmp_path / "zed_sbs.avi"
    _side_by_side_video(path)
    cam = open_camera("uvc", source=path, resolution=None)
    with cam:
        assert cam.resolution == "VGA" and cam.image_size == (672, 376)
        frames = []
        with pytest.raises(EndOfStream):
            while True:
                f = cam.grab(1.0)
                if f is not None:
                    frames.append(f)
    assert len(frames) == 12 and [f.index for f in frames] == list(range(12))
    for k, f in enumerate(frames):
        assert f.left.shape == (376, 672, 3) and f.right.shape == (376, 672, 3)
        row_l, row_r = f.left[188].astype(int), f.right[188].astype(int)
        col_l = np.nonzero(row_l.min(axis=1) > 150)[0].mean()  # white bar centre
        col_r = np.nonzero(row_r[:, 2] - row_r[:, 0] > 100)[0].mean()  # red bar centre
        assert abs(col_l - (20 * k + 19.5)) <= 1.5 and abs(col_r - (20 * k + 9.5)) <= 1.5
        assert f.metadata["camera"]["backend"] == "uvc" and f.metadata["imu"] is None
        assert f.metadata["frame_index"] == k
    assert frames[-1].stamp.monotonic_ns > frames[0].stamp.monotonic_ns


def test_uvc_realtime_file_paced_and_errors(tmp_path):
    path = tmp_path / "sbs.avi"
    _side_by_side_video(path, n=6, fps=30)
    cam = open_camera("uvc", source=path, resolution="VGA", realtime=True)
    cam.open()
    t0 = time.monotonic()
    got = [cam.grab(1.0) for _ in range(6)]
    assert all(g is not None for g in got) and time.monotonic() - t0 >= 4.5 / 30
    cam.close()
    with pytest.raises(CameraError, match="no such video file"):
        open_camera("uvc", source=tmp_path / "none.avi")
    hd = open_camera("uvc", source=path, resolution="HD")
    with pytest.raises(CameraError, match="not the side-by-side 2560x720"):
        hd.open()
    odd = tmp_path / "odd.avi"
    import cv2

    vw = cv2.VideoWriter(str(odd), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    vw.write(np.zeros((480, 640, 3), np.uint8))
    vw.release()
    with pytest.raises(CameraError, match="not a ZED2 side-by-side mode"):
        open_camera("uvc", source=odd, resolution=None).open()


def test_uvc_device_modes_are_validated():
    with pytest.raises(CameraError, match="VGA runs at 15, 30, 60, 100 fps"):
        open_camera("uvc", source=0, resolution="VGA", fps=25)
    with pytest.raises(CameraError, match="2K runs at 15 fps"):
        open_camera("uvc", source=0, resolution="2K", fps=30)


def _session(root: Path, n: int = 10, rate: float = 20.0) -> None:
    import cv2

    w = StereoSessionWriter(root)
    for k in range(n):
        img = np.full((376, 672, 3), 10 * k, np.uint8)
        stamp = Stamp(1_000_000_000 + int(k / rate * 1e9), 1_700_000_000_000_000_000 + int(k / rate * 1e9))
        md = build_metadata(k, stamp, camera={"resolution": "VGA", "fps": rate, "serial_number": 5})
        w.write(StereoFrame(k, img, cv2.flip(img, 1), stamp, md))
    w.close()


def test_playback_fast_and_real_speed(tmp_path):
    _session(tmp_path, n=10, rate=20.0)
    cam = open_camera("playback", session=tmp_path, speed=None)
    assert cam.resolution == "VGA" and cam.fps == 20 and cam.serial_number == 5
    with cam:
        frames = [cam.grab(0.5) for _ in range(10)]
        with pytest.raises(EndOfStream):
            cam.grab(0.5)
    reader = StereoSessionReader(tmp_path)
    assert [f.stamp for f in frames] == [e.stamp for e in reader.entries]  # recorded stamps kept
    assert [f.metadata["frame_index"] for f in frames] == list(range(10))
    cam = open_camera("playback", session=tmp_path, speed=2.0)
    with cam:
        t0 = time.monotonic()
        got = [cam.grab(1.0) for _ in range(10)]
        elapsed = time.monotonic() - t0
    assert all(g is not None for g in got)
    assert 9 / 20 / 2 * 0.9 <= elapsed < 1.0  # 0.45 s of recording at x2


def test_playback_skips_bad_frames_by_name(tmp_path):
    _session(tmp_path, n=6)
    bad = tmp_path / "stereo" / "right" / "000003.jpg"
    bad.write_bytes(bad.read_bytes()[:500])
    cam = open_camera("playback", session=tmp_path, speed=None)
    with cam:
        idx = []
        with pytest.raises(EndOfStream):
            while True:
                idx.append(cam.grab(0.5).index)
    assert idx == [0, 1, 2, 4, 5]
    assert len(cam.skipped) == 1 and cam.skipped[0].path == bad and "000003.jpg" in cam.skipped[0].reason
    with pytest.raises(CameraError, match="no stereo folder"):
        open_camera("playback", session=tmp_path / "nothing")


def test_capture_thread_counters_and_recording(tmp_path):
    _session(tmp_path / "src", n=15)
    cam = open_camera("playback", session=tmp_path / "src", speed=None)
    writer = StereoSessionWriter(tmp_path / "copy")
    failures = []

    def flaky(frame):
        if frame.index == 4:
            failures.append(frame.index)
            raise RuntimeError("consumer bug")

    ended = []
    cap = CaptureThread(cam, writer.write, on_end=lambda: ended.append(True))
    cap.add_callback(flaky)
    cap.start()
    cap.join(10)
    counters = cap.counters()
    cap.stop()
    stats = writer.close()
    assert counters["frames"] == 15 and counters["ended"] and counters["callback_errors"] == 1
    assert "consumer bug" in counters["last_error"] and ended == [True] and not cam.is_open
    assert stats["written"] == 15 and len(StereoSessionReader(tmp_path / "copy")) == 15


class _FailingCamera(StereoCamera):
    backend = "test-failing"
    strict_modes = False

    def _do_open(self):
        pass

    def _do_close(self):
        pass

    def _do_grab(self, timeout):
        raise CameraError("USB reset")


def test_capture_thread_stops_after_repeated_errors():
    cap = CaptureThread(_FailingCamera(), lambda f: None, max_consecutive_errors=3)
    cap.start()
    cap.join(5)
    c = cap.counters()
    assert c["errors"] == 3 and not c["running"] and c["last_error"] == "USB reset"


class _BadImageCamera(_FailingCamera):
    def _do_grab(self, timeout):
        return self._make_frame(np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint8), Stamp(0, 0))


def test_public_methods_validate():
    cam = _BadImageCamera()
    with pytest.raises(CameraError, match="not open"):
        cam.grab()
    cam.open()
    with pytest.raises(CameraError, match="HxWx3 uint8"):
        cam.grab()
    with pytest.raises(CameraError, match="unknown camera setting"):
        cam.set(brightness=3)
    with pytest.raises(CameraError, match="exposure_percent"):
        cam.set(exposure_percent=150)
    assert cam.set(gain_percent=30, fps=42) == {"gain_percent": 30, "fps": 42.0}
    assert cam.info()["gain_percent"] == 30 and cam.info()["fps"] == 42.0
    with pytest.raises(CameraError, match="unknown camera backend"):
        open_camera("gopro")
    with pytest.raises(CameraError, match="unexpected keyword"):
        open_camera("uvc", bogus=1)


@pytest.mark.skipif(sdk_available(), reason="pyzed is installed")
def test_zed_sdk_backend_without_pyzed_says_so():
    with pytest.raises(CameraError, match="ZED SDK .pyzed. is not available"):
        open_camera("zed", resolution="VGA", fps=15)


def test_settings_build_camera_and_writer(tmp_path):
    from oaworkstation.live.cameras import open_camera_from_settings
    from oaworkstation.recording.playback_camera import PlaybackStereoCamera
    from oaworkstation.settings import Settings

    _session(tmp_path / "s", n=3)
    settings = Settings()
    settings.set("camera.backend", "playback")
    settings.set("camera.playback_session", str(tmp_path / "s"))
    settings.set("camera.playback_speed", 0.0)
    cam = open_camera_from_settings(settings)
    assert isinstance(cam, PlaybackStereoCamera) and cam.speed is None and cam.loop
    settings.set("recording.drop_policy", "drop-oldest")
    settings.set("recording.jpeg_quality", 70)
    w = StereoSessionWriter.from_settings(tmp_path / "out", settings)
    assert w.quality == 70 and w._pool.policy == "drop-oldest"
    w.close()


def test_oaw_zed_cli_record_frames_rebuild(tmp_path):
    import json
    import subprocess
    import sys

    def oaw(*args):
        return subprocess.run([sys.executable, "-m", "oaworkstation", "zed", *args], capture_output=True,
                              text=True, timeout=120)

    src = tmp_path / "src"
    _session(src, n=5)
    out = tmp_path / "copy"
    r = oaw("record", str(out), "--backend", "playback", "--source", str(src), "--seconds", "3")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["written"] == 5 and summary["dropped"] == 0
    r = oaw("frames", str(out), "--check")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert [row["frame_index"] for row in rows] == list(range(5)) and "5 usable" in r.stderr
    (out / "stereo" / "index.csv").unlink()
    bad = out / "stereo" / "left" / "000002.jpg"
    bad.write_bytes(bad.read_bytes()[:300])
    r = oaw("frames", str(out), "--check")
    assert r.returncode == 1 and "000002.jpg" in r.stderr
    r = oaw("rebuild-index", str(out))
    assert r.returncode == 0 and json.loads(r.stdout)["frames"] == 4 and "000002.jpg" in r.stderr
    assert oaw("frames", str(tmp_path / "none")).returncode == 2
    assert oaw("record", str(tmp_path / "x"), "--backend", "uvc", "--source", "/nonexistent.avi").returncode == 2


def test_calibration_file_option_and_device_index_alias(tmp_path, repo_root):
    cam = open_camera("uvc", device_index=3, resolution="VGA", fps=30,
                      calibration_file=str(repo_root / "oaworkstation" / "resources" / "calib" / "SN28145137.conf"))
    assert cam.source == 3 and cam.calibration().image_size == (672, 376)
    with pytest.raises(CameraError, match="camera calibration: .*no such|camera calibration: .*cannot read"):
        open_camera("uvc", device_index=0, calibration_file=str(tmp_path / "missing.json"))
