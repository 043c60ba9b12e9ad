"""Image features for stereo VO on rectified pairs: corners, KLT tracks, row-constrained stereo matches.

OpenCV does the per-pixel work (goodFeaturesToTrack, calcOpticalFlowPyrLK); the Python
here is only the bookkeeping over a few hundred points per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class FeatureParams:
    max_corners: int = 600
    quality: float = 0.005
    min_distance_px: int = 12
    klt_window: int = 21
    klt_levels: int = 3
    klt_fb_max_px: float = 1.0  # forward-backward check
    stereo_max_dy_px: float = 1.0  # rows of a rectified pair agree
    min_disparity_px: float = 1.0
    max_disparity_frac: float = 0.5  # of the image width
    border_px: int = 8


_TERM = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def to_gray(image: np.ndarray) -> np.ndarray:
    """Grey uint8 from grey or BGR (what the readers give)."""
    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[:, :, 0]
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def detect_corners(gray: np.ndarray, existing_px: np.ndarray, params: FeatureParams,
                   max_new: int | None = None) -> np.ndarray:
    """New corners (N, 2) float32 away from the ones already tracked (grid-like spread via min distance)."""
    want = params.max_corners - len(existing_px) if max_new is None else max_new
    if want <= 0:
        return np.empty((0, 2), np.float32)
    mask = np.zeros(gray.shape, np.uint8)
    b = params.border_px
    mask[b:-b, b:-b] = 255
    for x, y in np.asarray(existing_px, dtype=np.float32).reshape(-1, 2):
        cv2.circle(mask, (int(round(x)), int(round(y))), params.min_distance_px, 0, -1)
    corners = cv2.goodFeaturesToTrack(gray, maxCorners=int(want), qualityLevel=params.quality,
                                      minDistance=params.min_distance_px, mask=mask, blockSize=7)
    if corners is None:
        return np.empty((0, 2), np.float32)
    return corners.reshape(-1, 2).astype(np.float32)


def track_klt(prev_gray: np.ndarray, gray: np.ndarray, prev_px: np.ndarray, params: FeatureParams,
              predicted_px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """KLT from prev to current with a forward-backward check; returns (px (N, 2), ok (N,))."""
    n = len(prev_px)
    if n == 0:
        return np.empty((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.asarray(prev_px, np.float32).reshape(-1, 1, 2)
    win = (params.klt_window, params.klt_window)
    flags = 0
    guess = None
    if predicted_px is not None:
        guess = np.asarray(predicted_px, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, guess, winSize=win, maxLevel=params.klt_levels,
                                         criteria=_TERM, flags=flags)
    p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, p0.copy(), winSize=win,
                                            maxLevel=params.klt_levels, criteria=_TERM,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2)
    fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    h, w = gray.shape[:2]
    b = params.border_px / 2
    ok = ((st.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & (fb < params.klt_fb_max_px)
          & (p1[:, 0] >= b) & (p1[:, 0] < w - b) & (p1[:, 1] >= b) & (p1[:, 1] < h - b))
    return p1, ok


def match_stereo(left_gray: np.ndarray, right_gray: np.ndarray, left_px: np.ndarray, params: FeatureParams,
                 disparity_guess: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Right-image columns of left points on a rectified pair: KLT along the row, checked both ways.

    Returns (right_x (N,), ok (N,)); ok needs |dy| small, a positive disparity in range
    and the right-to-left track landing back on the left point.
    """
    n = len(left_px)
    if n == 0:
        return np.empty(0), np.zeros(0, bool)
    p0: np.ndarray = np.asarray(left_px, np.float32).reshape(-1, 1, 2)  # (n, 1, 2) as KLT wants, later (n, 2)
    guess = p0.copy()
    guess[:, 0, 0] -= np.broadcast_to(np.asarray(disparity_guess, np.float32), (n,))
    win = (params.klt_window, params.klt_window)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(left_gray, right_gray, p0, guess, winSize=win,
                                         maxLevel=params.klt_levels, criteria=_TERM,
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(right_gray, left_gray, p1, p0.copy(), winSize=win,
                                            maxLevel=params.klt_levels, criteria=_TERM,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2)
    p0 = p0.reshape(-1, 2)
    disparity = p0[:, 0] - p1[:, 0]
    fb = np.linalg.norm(p0b.reshape(-1, 2) - p0, axis=1)
    w = left_gray.shape[1]
    ok = ((st.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & (fb < params.klt_fb_max_px)
          & (np.abs(p1[:, 1] - p0[:, 1]) < params.stereo_max_dy_px)
          & (disparity > params.min_disparity_px) & (disparity < params.max_disparity_frac * w)
          & (p1[:, 0] >= 0))
    return p1[:, 0].astype(np.float64), ok
