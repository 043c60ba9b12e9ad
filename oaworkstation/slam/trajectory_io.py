"""Trajectory and map files in the formats other tools read.

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line (camera_to_world), what evo reads.
- KITTI poses: a 3 x 4 camera_to_world matrix per line, row-major, no time stamps.
- keyframes.csv: one keyframe per line with its pose.
- PLY: binary little-endian coloured points (open3d, MeshLab, CloudCompare read it).
- COLMAP text model: cameras.txt, images.txt, points3D.txt (pycolmap / COLMAP open it).
All writers go through oaworkstation.fileio's atomic writers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from oaworkstation.fileio import write_bytes_atomic, write_text_atomic


class TrajectoryFormatError(ValueError):
    """A trajectory file that cannot be read: the message names the file and the line."""


def write_tum(path: str | Path, times: np.ndarray, camera_to_world: np.ndarray) -> Path:
    q = Rotation.from_matrix(camera_to_world[:, :3, :3]).as_quat()  # x y z w
    t = camera_to_world[:, :3, 3]
    lines = [f"{ts:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {r[0]:.9f} {r[1]:.9f} {r[2]:.9f} {r[3]:.9f}"
             for ts, p, r in zip(times, t, q)]
    return write_text_atomic(path, "\n".join(lines) + ("\n" if lines else ""))


def _numeric_rows(path: Path, width: int, what: str) -> np.ndarray:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TrajectoryFormatError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryFormatError(f"{path}: cannot read ({exc})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != width:
            raise TrajectoryFormatError(f"{path}: line {n}: {len(parts)} values, {what} has {width}")
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise TrajectoryFormatError(f"{path}: line {n}: not numbers") from None
    if not rows:
        raise TrajectoryFormatError(f"{path}: no poses")
    return np.array(rows)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path)
    rows = _numeric_rows(path, 8, "a TUM line (t tx ty tz qx qy qz qw)")
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    if np.any(norms < 1e-6):
        raise TrajectoryFormatError(f"{path}: line with a zero quaternion")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def read_kitti_poses(path: str | Path) -> np.ndarray:
    path = Path(path)
    rows = _numeric_rows(path, 12, "a KITTI pose (3 x 4 matrix)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def write_kitti_poses(path: str | Path, camera_to_world: np.ndarray) -> Path:
    lines = [" ".join(f"{v:.9e}" for v in pose[:3, :].reshape(-1)) for pose in camera_to_world]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def read_ground_truth(path: str | Path, frame_times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """TUM (8 columns) or KITTI poses (12 columns, times = frame_times by line)."""
    path = Path(path)
    try:
        first = next((line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")), "")
    except FileNotFoundError:
        raise TrajectoryFormatError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryFormatError(f"{path}: cannot read ({exc})") from None
    n = len(first.replace(",", " ").split())
    if n == 8:
        return read_tum(path)
    if n == 12:
        poses = read_kitti_poses(path)
        if frame_times is None:
            raise TrajectoryFormatError(f"{path}: KITTI poses have no time stamps and no frame times were given")
        if len(poses) != len(frame_times):
            raise TrajectoryFormatError(f"{path}: {len(poses)} KITTI poses for {len(frame_times)} frames")
        return np.asarray(frame_times, float), poses
    raise TrajectoryFormatError(f"{path}: line 1 has {n} values: neither TUM (8) nor KITTI poses (12)")


def write_keyframes_csv(path: str | Path, rows: list[dict]) -> Path:
    header = "keyframe,frame,time_s,tx,ty,tz,qx,qy,qz,qw,points"
    out = [header]
    for r in rows:
        pose = r["camera_to_world"]
        q = Rotation.from_matrix(pose[:3, :3]).as_quat()
        t = pose[:3, 3]
        out.append(f"{r['keyframe']},{r['frame']},{r['time_s']:.6f},{t[0]:.9f},{t[1]:.9f},{t[2]:.9f},"
                   f"{q[0]:.9f},{q[1]:.9f},{q[2]:.9f},{q[3]:.9f},{r['points']}")
    return write_text_atomic(path, "\n".join(out) + "\n")


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    record = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    record["x"], record["y"], record["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    record["r"], record["g"], record["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return write_bytes_atomic(path, header.encode("ascii") + record.tobytes())


def write_colmap_text(folder: str | Path, intrinsics, keyframes: list[dict], points: dict[int, tuple]) -> Path:
    """A COLMAP text model of the keyframes' left images.

    keyframes: dicts with image_id, name, world_to_camera (4x4), observations [(x, y, point3D_id)];
    points: point3D_id -> (xyz, rgb, [(image_id, point2D_idx), ...]). One PINHOLE camera.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cams = ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n1 PINHOLE {intrinsics.width} {intrinsics.height} "
            f"{intrinsics.fx:.9g} {intrinsics.fy:.9g} {intrinsics.cx:.9g} {intrinsics.cy:.9g}\n")
    write_text_atomic(folder / "cameras.txt", cams)
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(keyframes)}"]
    for kf in keyframes:
        pose = kf["world_to_camera"]
        qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
        t = pose[:3, 3]
        lines.append(f"{kf['image_id']} {qw:.12g} {qx:.12g} {qy:.12g} {qz:.12g} {t[0]:.12g} {t[1]:.12g} {t[2]:.12g} "
                     f"1 {kf['name']}")
        lines.append(" ".join(f"{x:.3f} {y:.3f} {pid}" for x, y, pid in kf["observations"]))
    write_text_atomic(folder / "images.txt", "\n".join(lines) + "\n")
    plines = ["# 3D point list with one line of data per point:",
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
              f"# Number of points: {len(points)}"]
    for pid, (xyz, rgb, track) in points.items():
        plines.append(f"{pid} {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g} {int(rgb[0])} {int(rgb[1])} {int(rgb[2])} 0 "
                      + " ".join(f"{i} {j}" for i, j in track))
    write_text_atomic(folder / "points3D.txt", "\n".join(plines) + "\n")
    return folder
