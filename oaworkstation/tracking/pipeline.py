"""Pilot assist on one ping: detection -> profile and warning -> world placement -> tracker -> guidance.

One object the GUI's processing worker, the session workflow and the
benchmarks share, so they all run exactly the same processing. It takes
arrays and a pose (no sessions, no devices); ``process`` is called once per
ping, in time order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oaworkstation.geometry.transforms import Transform
from oaworkstation.tracking.detection import DetectorConfig, PingDetections, detect
from oaworkstation.tracking.guidance import Guidance, guidance_to, select_track
from oaworkstation.tracking.profile import (
    CollisionMonitor,
    CollisionStatus,
    ProfileConfig,
    WarningConfig,
    obstacle_profile,
)
from oaworkstation.tracking.tracker import (
    FieldOfView,
    Measurements,
    MultiTargetTracker,
    Track,
    TrackerConfig,
    place_detections,
)


@dataclass
class PingResult:
    time_s: float
    detections: PingDetections
    measurements: Measurements
    profile_m: np.ndarray
    collision: CollisionStatus
    tracks: list[Track]
    guidance: Guidance | None
    track_rows: list[dict] = field(default_factory=list)


class PilotAssist:
    """Stateful per-ping processing (tracker and collision history inside)."""

    def __init__(self, detector: DetectorConfig | None = None, profile: ProfileConfig | None = None,
                 warning: WarningConfig | None = None, tracker: TrackerConfig | None = None,
                 optical_range_m: float = 2.0, elevation_deg: float = 0.0):
        self.detector = detector or DetectorConfig()
        self.profile_config = profile or ProfileConfig()
        self.monitor = CollisionMonitor(warning)
        self.tracker = MultiTargetTracker(tracker)
        self.optical_range_m = optical_range_m
        self.elevation_deg = elevation_deg
        self.selected_id: int | None = None
        self._geometry: tuple | None = None

    def select(self, track_id: int | None) -> None:
        """The pilot's choice (a click on the fan or the track list); None: the nearest confirmed track."""
        self.selected_id = track_id

    def process(self, time_s: float, image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float,
                sonar_to_world: Transform, heading_deg: float | None = None,
                velocity_world: np.ndarray | None = None, camera_to_world: Transform | None = None,
                first_range_m: float | None = None) -> PingResult:
        """One ping. ``first_range_m``: row 0's range (default half a bin, as the Oculus)."""
        image = np.asarray(image)
        bearings_deg = np.asarray(bearings_deg, dtype=float)
        det = detect(image, bearings_deg, range_resolution_m, self.detector, keep_normalised=True,
                     first_range_m=first_range_m)
        prof = obstacle_profile(det, range_resolution_m, self.detector.min_range_m, self.profile_config)
        v_sonar = None
        if velocity_world is not None:
            v_s = sonar_to_world.rotation.T @ np.asarray(velocity_world, dtype=float)
            v_sonar = (float(v_s[0]), float(v_s[1]))
        geometry = (image.shape, round(float(range_resolution_m), 9), float(bearings_deg[0]), float(bearings_deg[-1]))
        if geometry != self._geometry:  # a range or mode change: the profile history no longer compares
            self.monitor.reset()
            if self._geometry is not None:
                self.tracker.forget_amplitudes()
            self._geometry = geometry
        collision = self.monitor.update(time_s, prof, bearings_deg, v_sonar)
        meas = place_detections(det.range_m, det.bearing_deg, det.extent_m, det.snr_db,
                                range_resolution_m * det.pool, sonar_to_world, self.tracker.config,
                                self.elevation_deg)
        max_range = det.first_range_m + image.shape[0] * range_resolution_m
        fov = FieldOfView(sonar_to_world, self.detector.min_range_m, max_range, float(bearings_deg[0]),
                          float(bearings_deg[-1]))
        # echoes cut by the fan's edge (their centroid is pulled inwards) are not tracked
        whole = ~det.at_edge
        tracked = meas if whole.all() else Measurements(meas.xy[whole], meas.z[whole], meas.cov[whole],
                                                        meas.snr_db[whole], meas.index[whole])
        tracks = self.tracker.step(time_s, tracked, fov)
        if heading_deg is None:
            fwd = sonar_to_world.rotation[:, 1]
            heading_deg = math.degrees(math.atan2(fwd[0], fwd[1]))
        sel = select_track(tracks, sonar_to_world.translation, self.selected_id)
        guid = (guidance_to(sel, sonar_to_world, heading_deg, velocity_world, self.optical_range_m, camera_to_world)
                if sel is not None else None)
        inv = sonar_to_world.inverse()
        rows = []
        for t in tracks:
            q = inv.apply(t.position_world)
            rows.append({"time_s": time_s, "track_id": t.id, "status": t.status,
                         "range_m": float(np.linalg.norm(q)), "bearing_deg": math.degrees(math.atan2(q[0], q[1])),
                         "x_m": float(t.x[0]), "y_m": float(t.x[1]), "z_m": float(t.z), "vx_m_s": float(t.x[2]),
                         "vy_m_s": float(t.x[3]), "sigma_xy_m": t.sigma_xy_m})
        return PingResult(time_s, det, meas, prof, collision, tracks, guid, rows)

    def process_frame(self, time_s, image, bearings_deg, range_resolution_m, sonar_to_world, heading_deg=None,
                      velocity_world=None, first_range_m=None) -> PingResult:
        """``process`` with the row-0 range given positionally (the workflows' frame records)."""
        return self.process(time_s, image, bearings_deg, range_resolution_m, sonar_to_world, heading_deg,
                            velocity_world, None, first_range_m)
