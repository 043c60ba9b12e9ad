"""Recording benchmark: stereo pairs through the writer pool at the ZED2's rates, and EXIF cost.

Targets: 672x376 pairs at 100 fps and 1280x720 pairs at 30 fps recorded
without a drop on this 2-core machine; EXIF write + read <= 1 ms per image.
Frames are fed in real time (paced like a camera) for a few seconds each; the
images are pool-like (smooth texture + sensor noise), so JPEG cost is realistic.

Run: .venv/bin/python benchmarks/bench_recording.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from oaworkstation.recording.stereo_session import StereoSessionReader, StereoSessionWriter
from oaworkstation.sensors.zed.exif import build_metadata, encode_jpeg, exif_bytes, insert_exif, parse_metadata
from oaworkstation.sensors.zed.types import StereoFrame
from oaworkstation.specs import resolution_size
from oaworkstation.timebase import Stamp


def pool_like_images(w: int, h: int, n: int = 4, seed: int = 0) -> list[np.ndarray]:
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        small = rng.integers(0, 255, (h // 16 + 1, w // 16 + 1, 3), np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.int16)
        img = img * 0.6 + 40 + rng.normal(0, 3.0, img.shape)  # murky water contrast + sensor noise
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def imu_fields(k: int) -> dict:
    return {"imu": {"orientation_xyzw": [0.01, 0.02, 0.03, 0.999], "linear_acceleration_mps2": [0.1, 9.8, 0.2],
                    "angular_velocity_radps": [0.001 * k, 0.0, 0.0]},
            "temperatures_c": {"imu": 21.5, "left": 24.6, "right": 24.9},
            "exposure": {"exposure_time_s": 0.004, "exposure_percent": -1, "gain_percent": -1},
            "sdk_pose": {"camera_to_world": np.eye(4).tolist(), "source": "bench"}}


def record_at_rate(resolution: str, fps: float, seconds: float, root: Path, quality: int = 90) -> dict:
    w, h = resolution_size(resolution)
    imgs = pool_like_images(w, h)
    writer = StereoSessionWriter(root, jpeg_quality=quality, threads=2, queue_frames=256, policy="drop-newest")
    n = int(round(seconds * fps))
    camera = {"serial_number": 28145137, "resolution": resolution, "fps": fps}
    t0 = time.perf_counter()
    late = 0
    for k in range(n):
        due = t0 + k / fps
        now = time.perf_counter()
        if now < due:
            time.sleep(due - now)
        elif now - due > 1.0 / fps:
            late += 1
        stamp = Stamp(time.monotonic_ns(), time.time_ns())
        md = build_metadata(k, stamp, camera=camera, **imu_fields(k))
        writer.write(StereoFrame(k, imgs[k % 4], imgs[(k + 1) % 4], stamp, md))
    feed_s = time.perf_counter() - t0
    stats = writer.close()
    total_s = time.perf_counter() - t0
    frames_ok = len(StereoSessionReader(root))
    busy = stats["busy_s"] / total_s / stats["threads"]
    return {"resolution": resolution, "fps": fps, "frames": n, "written": stats["written"],
            "dropped": stats["dropped"], "failed": stats["failed"], "max_queued": stats["max_queued"],
            "queue_size": stats["queue_size"], "feed_s": feed_s, "drain_s": total_s - feed_s,
            "ms_per_pair": stats["busy_s"] / max(1, stats["written"]) * 1e3, "worker_busy": busy,
            "late_ticks": late, "indexed": frames_ok}


def max_throughput(resolution: str, n: int, root: Path) -> float:
    """Pairs per second when frames come as fast as the pool takes them (policy block)."""
    w, h = resolution_size(resolution)
    imgs = pool_like_images(w, h)
    writer = StereoSessionWriter(root, threads=2, queue_frames=32, policy="block")
    t0 = time.perf_counter()
    for k in range(n):
        stamp = Stamp(time.monotonic_ns(), time.time_ns())
        writer.write(StereoFrame(k, imgs[k % 4], imgs[(k + 1) % 4], stamp, build_metadata(k, stamp, **imu_fields(k))))
    stats = writer.close()
    assert stats["written"] == n
    return n / (time.perf_counter() - t0)


def exif_cost(n: int = 2000) -> dict:
    img = pool_like_images(672, 376, 1)[0]
    md = build_metadata(1, Stamp(123, 1_765_000_000_000_000_000), camera={"serial_number": 28145137},
                        **imu_fields(1))
    jpeg = encode_jpeg(img, md)
    t0 = time.perf_counter()
    for k in range(n):
        md["frame_index"] = k
        data = insert_exif(jpeg, exif_bytes(md))
    t_write = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        back = parse_metadata(data)
    t_read = (time.perf_counter() - t0) / n
    assert back["frame_index"] == n - 1
    return {"write_ms": t_write * 1e3, "read_ms": t_read * 1e3, "total_ms": (t_write + t_read) * 1e3}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    ok = True
    tmp = Path(tempfile.mkdtemp(prefix="bench_recording_"))
    try:
        for res, fps in (("VGA", 100.0), ("HD", 30.0)):
            r = record_at_rate(res, fps, args.seconds, tmp / f"{res}_{int(fps)}")
            w, h = resolution_size(res)
            print(f"{w}x{h} pairs at {fps:g} fps for {args.seconds:g} s: {r['written']}/{r['frames']} written, "
                  f"dropped {r['dropped']}, failed {r['failed']}, max queue {r['max_queued']}/{r['queue_size']}, "
                  f"{r['ms_per_pair']:.2f} ms worker time per pair (2 JPEG+EXIF+write), pool busy "
                  f"{100 * r['worker_busy']:.0f}%; drain after feed "
                  f"{r['drain_s'] * 1e3:.0f} ms; late ticks {r['late_ticks']}")
            ok &= r["dropped"] == 0 and r["failed"] == 0 and r["indexed"] == r["frames"]
        for res, fps, n in (("VGA", 100.0, 400), ("HD", 30.0, 120)):
            rate = max_throughput(res, n, tmp / f"max_{res}")
            print(f"{res} unpaced: {rate:.0f} pairs/s sustained by the 2-thread pool = headroom x{rate / fps:.2f} over "
                  f"the {fps:g} fps target")
        e = exif_cost()
        print(f"EXIF per image: write {e['write_ms']:.3f} ms + read {e['read_ms']:.3f} ms = {e['total_ms']:.3f} ms "
              f"(target <= 1 ms: ratio {e['total_ms'] / 1.0:.3f}, headroom x{1.0 / e['total_ms']:.1f})")
        ok &= e["total_ms"] <= 1.0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("recording targets met" if ok else "recording targets NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
