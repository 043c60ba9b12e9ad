"""The plate's echo in the session calibration: onset rows from the pings, and the solve that uses them.

Why: with the elevation unknown, the cylinder marks see the sonar's tilt (omega, phi)
only through small azimuth shifts. The plate (and the tank floor, the same plane
z = 0 of the plate frame) is known in every camera frame from the coded-target
survey; in each beam the range at which that plane enters the vertical beam depends
on the sonar's height and tilt over it. ``sonar/plate_onset.py`` measures that onset
per beam; this module turns it into ``PlateOnset`` rows (the plane in that frame's
camera coordinates) and solves in two passes: the extraction needs the expected
plane, which needs the calibration, so the first solve uses the marks alone and
the onsets are re-extracted with each new estimate (a 1 deg error of the expected
plane moves an onset by about 3.5 mm at 1.5 m, a tenth of its own change with tilt).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC
from oaworkstation.geometry.transforms import Transform

DEFAULT_PASSES = 2
# One row every 16th valid beam: the onsets' errors come mostly from the plate's texture under the
# edge and are correlated 0.98 at the next beam, 0.6 at 8 and 0.4 at 16 beams apart
# (benchmarks/bench_plate_onset.py); the plate group's variance component sets their level.
ONSET_STRIDE = 16
MIN_ONSETS_PER_VIEW = 6


def plate_onset_rows(observations: Any, sonar_to_camera_opencv: Transform, vertical_aperture_deg: float, *,
                     min_range_m: float = 0.3, stride: int = ONSET_STRIDE,
                     plate_size_m: tuple[float, float] | None = None) -> tuple[list, list[str]]:
    """Onset rows of every still sonar view of an ObservationSet (its frames carry camera_to_world).

    ``plate_size_m``: the plate covers [0, w] x [0, h] of the plate frame; onsets past its end
    (on the darker floor) are refused. Returns the rows (in the set's camera convention) and
    notes for the report.
    """
    from oaworkstation.calibration.observations import PlateOnset
    from oaworkstation.sonar.plate_onset import extract_plate_onsets, plate_end_ranges

    step = stride
    frames = observations.frames or {}
    moving = observations.moving_frames  # the plane is known at the ping's instant only when still
    flip = OPENCV_FROM_PHOTOGRAMMETRIC if observations.convention == "photogrammetric" else np.eye(3)
    rows: list = []
    notes: list[str] = []
    for view in observations.sonar_views or []:
        info = frames.get(view.frame)
        if info is None or "camera_to_world" not in info or view.frame in moving:
            continue
        world_to_camera = Transform.from_matrix(np.asarray(info["camera_to_world"], float)).inverse()
        # plane z = 0 of the plate frame in this camera (OpenCV): n_c . X_c = d_c, n_c pointing up
        n_c = world_to_camera.rotation @ np.array([0.0, 0.0, 1.0])
        d_c = float(n_c @ world_to_camera.translation)
        # ... and in the sonar frame: n_s . X_s = d_c - n_c . t  (= -distance, n_s towards the sonar)
        s2c = sonar_to_camera_opencv
        n_s = s2c.rotation.T @ n_c
        dist = -(d_c - float(n_c @ s2c.translation)) / s2c.scale
        if dist <= 0:
            notes.append(f"plate echo, frame {view.frame}: the sonar is not above the plate's plane; skipped")
            continue
        plate_end = None
        if plate_size_m is not None:
            sonar_to_plate = world_to_camera.inverse() @ s2c
            plate_end = plate_end_ranges(sonar_to_plate, np.asarray(view.bearings_deg, float), plate_size_m,
                                         vertical_aperture_deg)
        try:
            found = extract_plate_onsets(np.asarray(view.intensity), np.asarray(view.bearings_deg, float),
                                         float(view.range_resolution_m), vertical_aperture_deg, (n_s, dist),
                                         min_range_m=min_range_m, plate_end_m=plate_end)
        except ValueError as exc:
            notes.append(f"plate echo, frame {view.frame}: {exc}")
            continue
        idx = np.flatnonzero(found.valid)
        idx = idx[(idx - idx.min()) % step == 0] if idx.size else idx
        if idx.size < MIN_ONSETS_PER_VIEW:
            notes.append(f"plate echo, frame {view.frame}: {idx.size} usable beams (< {MIN_ONSETS_PER_VIEW}); skipped")
            continue
        n_out = flip @ n_c  # the plane is carried in the camera frame; the sonar frame was only the hint
        for k in idx:
            rows.append(PlateOnset(view.frame, float(found.bearing_deg[k]), float(found.range_m[k]),
                                   (float(n_out[0]), float(n_out[1]), float(n_out[2])), d_c,
                                   sigma_range_m=float(found.sigma_m[k]),
                                   source=f"plate echo, frame {view.frame}, beam {int(k)}"))
    return rows, notes


def solve_with_plate_echo(observations: Any, calibration_options: Any, *, passes: int = DEFAULT_PASSES,
                          plate_size_m: tuple[float, float] | None = None) -> Any:
    """The Helmert solve; with use_plate_onsets, re-solved with the plate's onset rows ``passes`` times."""
    from oaworkstation.calibration.adjustment import solve

    result = solve(observations, calibration_options)
    if not getattr(calibration_options, "use_plate_onsets", False) or not observations.sonar_views:
        return result
    aperture = float(calibration_options.vertical_aperture_deg)
    for _ in range(passes):
        rows, notes = plate_onset_rows(observations, result.sonar_to_camera_opencv(), aperture,
                                       plate_size_m=plate_size_m)
        if not rows:
            result.notes += notes + ["plate echo: no usable onsets; the marks alone were used"]
            return result
        with_plate = replace(observations, plate_onsets=rows)
        result = solve(with_plate, calibration_options)
    result.notes += notes
    return result
