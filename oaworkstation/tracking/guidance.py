"""Guidance to a selected track: range, relative bearing, closing speed, time to arrival, hand-off.

The selected track is the one the pilot clicked (by id), or by default the
nearest confirmed track. All quantities are horizontal (the sonar does not
measure the target's height): range from the sonar to the track, bearing
relative to the vehicle's heading (positive to starboard), closing speed =
the rate at which that range shrinks given the vehicle's and the track's
velocities, time to arrival = range / closing speed while closing.

The camera hand-off: the sonar measures (range, azimuth) but not elevation,
so the target lies somewhere on an arc across the vertical aperture; mapped
through ``sonar_to_camera`` and projected with the camera's intrinsics it is
the curve along which the pilot (or a detector) should look in the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, project
from oaworkstation.geometry.sonar import elevation_arc, sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.tracking.tracker import Track


@dataclass(frozen=True)
class Guidance:
    track_id: int
    range_m: float
    bearing_deg: float             # relative to the vehicle heading, + starboard
    closing_m_s: float             # + when closing
    time_to_arrival_s: float       # NaN when not closing
    in_optical_range: bool
    sonar_range_m: float           # slant range in the sonar frame at the assumed elevation
    sonar_azimuth_deg: float

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.__dict__.items()}


def select_track(tracks: list[Track], vehicle_xy: np.ndarray, track_id: int | None = None) -> Track | None:
    """The track with ``track_id`` if alive, else the nearest confirmed one (None without any)."""
    if track_id is not None:
        for t in tracks:
            if t.id == track_id:
                return t
    confirmed = [t for t in tracks if t.confirmed]
    if not confirmed:
        return None
    d = [float(np.hypot(*(t.x[:2] - vehicle_xy[:2]))) for t in confirmed]
    return confirmed[int(np.argmin(d))]


def guidance_to(track: Track, sonar_to_world: Transform, heading_deg: float,
                vehicle_velocity_world: np.ndarray | None = None, optical_range_m: float = 2.0,
                camera_to_world: Transform | None = None) -> Guidance:
    """Guidance from the vehicle (at the sonar) to ``track``.

    ``heading_deg``: clockwise from North (world +y), as the vehicle reports.
    ``optical_range_m`` is measured from the camera when ``camera_to_world`` is
    given, else from the sonar.
    """
    o = sonar_to_world.translation
    d = track.x[:2] - o[:2]
    rng = float(np.hypot(*d))
    bearing_world = math.degrees(math.atan2(d[0], d[1]))  # clockwise from North
    rel = (bearing_world - heading_deg + 180.0) % 360.0 - 180.0
    v_rel = track.x[2:4] - (np.zeros(2) if vehicle_velocity_world is None else np.asarray(vehicle_velocity_world)[:2])
    closing = float(-(d @ v_rel) / max(rng, 1e-6))
    tta = rng / closing if closing > 1e-3 else math.nan
    origin = camera_to_world.translation if camera_to_world is not None else o
    optical = float(np.hypot(*(track.x[:2] - origin[:2]))) <= optical_range_m
    q = sonar_to_world.inverse().apply(track.position_world)
    sr, sa, _ = sonar_to_polar(q)
    return Guidance(track.id, rng, float(rel), closing, float(tta), bool(optical), float(sr), math.degrees(float(sa)))


def elevation_arc_pixels(range_m: float, azimuth_deg: float, sonar_to_camera: Transform,
                         intrinsics: CameraIntrinsics, vertical_aperture_deg: float, n: int = 21) -> np.ndarray:
    """(n, 2) pixels of the target's elevation arc in the camera image (NaN where behind the camera).

    Points outside the image are kept (the caller clips the polyline to the image).
    """
    arc_s = elevation_arc(range_m, math.radians(azimuth_deg), vertical_aperture_deg, n)
    arc_c = sonar_to_camera.apply(arc_s)
    return project(arc_c, intrinsics)
