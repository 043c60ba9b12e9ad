"""The map's datum from the coded plate: decoded target ids + their known plate positions.

The caller passes the plate layout as arrays (ids and xyz in the plate / pool world
frame: origin at the plate corner, plate top z = 0) and one keyframe's detections (ids
and rectified pixel centres); no detector or file format is assumed here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PlateDatum:
    plate_to_camera: np.ndarray  # 4x4: plate (world) points -> this keyframe's camera
    targets: int
    rms_px: float
    inliers: np.ndarray | None = None  # rows of the given ids / pixels that the pose explains (< 3 px)


def plate_pose_from_targets(ids: np.ndarray, pixels: np.ndarray, layout_ids: np.ndarray, layout_xyz: np.ndarray,
                            camera_matrix: np.ndarray, *, min_targets: int = 8,
                            max_rms_px: float = 1.5) -> PlateDatum | None:
    """PnP of the decoded targets against the layout (RANSAC, then LM); None if too few or a poor fit."""
    lookup = {int(i): k for k, i in enumerate(np.asarray(layout_ids).reshape(-1))}
    rows = [(lookup[int(i)], k) for k, i in enumerate(np.asarray(ids).reshape(-1)) if int(i) in lookup]
    given_row = np.array([r[1] for r in rows], dtype=np.int64)
    if len(rows) < min_targets:
        return None
    obj = np.asarray(layout_xyz, float)[[r[0] for r in rows]]
    img = np.asarray(pixels, float).reshape(-1, 2)[[r[1] for r in rows]]
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, camera_matrix, None, reprojectionError=3.0,
                                                 iterationsCount=200, flags=cv2.SOLVEPNP_IPPE
                                                 if np.allclose(obj[:, 2], obj[0, 2]) else cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < min_targets:
        return None
    inl = np.asarray(inliers, np.intp).reshape(-1)
    for _ in range(2):  # refine, then take back every target the refined pose explains
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], camera_matrix, None, rvec, tvec)
        proj_all, _ = cv2.projectPoints(obj, rvec, tvec, camera_matrix, None)
        inl = np.flatnonzero(np.linalg.norm(proj_all.reshape(-1, 2) - img, axis=1) < 3.0)
        if len(inl) < min_targets:
            return None
    proj, _ = cv2.projectPoints(obj[inl], rvec, tvec, camera_matrix, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img[inl]) ** 2, axis=1))))
    if rms > max_rms_px:
        return None
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec.reshape(3)
    return PlateDatum(pose, int(len(inl)), rms, given_row[inl])


def plate_from_slam_world(datum: PlateDatum, keyframe_world_to_camera: np.ndarray) -> np.ndarray:
    """4x4 SLAM world -> plate frame, from the plate's pose seen in one keyframe."""
    camera_to_plate = np.linalg.inv(datum.plate_to_camera)
    return camera_to_plate @ np.asarray(keyframe_world_to_camera, float)
