"""Trajectory accuracy: ATE after an SE(3) Umeyama alignment, RPE per metre travelled, scale error.

Association and alignment follow evo's evo_ape defaults (nearest time stamp within
10 ms; Umeyama 1991 least-squares alignment of the positions, no scale for ATE since
stereo is metric), so `ate_rmse_m` agrees with `evo_ape tum REF EST -a`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def associate(ref_times: np.ndarray, est_times: np.ndarray, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ref, est) of nearest stamps within max_diff_s, each stamp used once."""
    ref_times = np.asarray(ref_times, float)
    est_times = np.asarray(est_times, float)
    if ref_times.size == 0 or est_times.size == 0:
        return np.empty(0, int), np.empty(0, int)
    order = np.argsort(ref_times)
    sorted_ref = ref_times[order]
    pos = np.clip(np.searchsorted(sorted_ref, est_times), 1, len(sorted_ref) - 1) if len(sorted_ref) > 1 else \
        np.zeros(len(est_times), int)
    if len(sorted_ref) > 1:
        left = pos - 1
        pick = np.where(np.abs(sorted_ref[left] - est_times) <= np.abs(sorted_ref[pos] - est_times), left, pos)
    else:
        pick = pos
    diff = np.abs(sorted_ref[pick] - est_times)
    ok = diff <= max_diff_s
    ref_idx, est_idx = order[pick[ok]], np.flatnonzero(ok)
    _, first = np.unique(ref_idx, return_index=True)
    keep = np.sort(first)
    return ref_idx[keep], est_idx[keep]


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |target - (s R source + t)|^2 (Umeyama 1991)."""
    source = np.asarray(source, float)
    target = np.asarray(target, float)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    rotation = u @ s_fix @ vt
    scale = 1.0
    if with_scale:
        var_s = np.mean(np.sum(xs * xs, axis=1))
        scale = float(np.trace(np.diag(d) @ s_fix) / var_s)
    translation = mu_t - scale * rotation @ mu_s
    return rotation, translation, scale


def path_length(positions: np.ndarray) -> float:
    positions = np.asarray(positions, float)
    return float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))) if len(positions) > 1 else 0.0


def _rotation_angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class TrajectoryErrors:
    matched: int
    ate_rmse_m: float
    path_length_m: float
    rpe_trans_m_per_m: float
    rpe_rot_deg_per_m: float
    scale_error: float
    end_point_error_m: float
    aligned_camera_to_world: np.ndarray  # the estimate after the SE(3) alignment (matched poses)

    def as_dict(self) -> dict:
        return {"ate_rmse_m": self.ate_rmse_m, "path_length_m": self.path_length_m,
                "rpe_trans_m_per_m": self.rpe_trans_m_per_m, "rpe_rot_deg_per_m": self.rpe_rot_deg_per_m,
                "scale_error": self.scale_error, "matched_poses": self.matched,
                "end_point_error_m": self.end_point_error_m}


def trajectory_errors(ref_times: np.ndarray, ref_poses: np.ndarray, est_times: np.ndarray, est_poses: np.ndarray,
                      *, max_diff_s: float = 0.01, rpe_segment_frac: float = 0.1) -> TrajectoryErrors:
    """ATE / RPE / scale error of camera_to_world estimates against a reference.

    RPE: for every matched pose i, the pose j a path length d later (d = rpe_segment_frac
    of the reference path), the translation and rotation of (ref_i^-1 ref_j)^-1 (est_i^-1
    est_j), divided by d and averaged. Scale error: |s - 1| of a Sim(3) Umeyama alignment.
    """
    ri, ei = associate(ref_times, est_times, max_diff_s)
    if len(ri) < 3:
        raise ValueError(f"only {len(ri)} poses match the reference by time stamp (within {max_diff_s} s)")
    ref = np.asarray(ref_poses, float)[ri]
    est = np.asarray(est_poses, float)[ei]
    rot, trans, _ = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=False)
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = rot, trans
    aligned = align @ est
    err = np.linalg.norm(aligned[:, :3, 3] - ref[:, :3, 3], axis=1)
    ate = float(np.sqrt(np.mean(err * err)))
    length = path_length(ref[:, :3, 3])
    _, _, scale = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=True)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))])
    d = max(rpe_segment_frac * length, 1e-9)
    t_err, r_err = [], []
    for i in range(len(ref)):
        j = int(np.searchsorted(cum, cum[i] + d))
        if j >= len(ref):
            break
        seg = cum[j] - cum[i]
        rel_ref = np.linalg.inv(ref[i]) @ ref[j]
        rel_est = np.linalg.inv(est[i]) @ est[j]
        e = np.linalg.inv(rel_ref) @ rel_est
        t_err.append(np.linalg.norm(e[:3, 3]) / seg)
        r_err.append(_rotation_angle_deg(e[:3, :3]) / seg)
    return TrajectoryErrors(
        matched=len(ri), ate_rmse_m=ate, path_length_m=length,
        rpe_trans_m_per_m=float(np.mean(t_err)) if t_err else float("nan"),
        rpe_rot_deg_per_m=float(np.mean(r_err)) if r_err else float("nan"),
        scale_error=float(abs(scale - 1.0)), end_point_error_m=float(err[-1]), aligned_camera_to_world=aligned)
