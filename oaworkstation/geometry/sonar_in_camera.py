"""Where a sonar measurement can be in the camera image: the opto-acoustic hand-off.

The sonar loses the elevation, so one (range, azimuth) is an arc in 3D over the
vertical aperture (eq. 1); with a calibrated sonar_to_camera the arc projects to a
curve in the left image, the place the camera should look for the sonar's target.
"""

from __future__ import annotations

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, project
from oaworkstation.geometry.sonar import elevation_arc
from oaworkstation.geometry.transforms import Transform


def elevation_arc_pixels(range_m: float, azimuth_deg: float, sonar_to_camera: Transform,
                         intrinsics: CameraIntrinsics, vertical_aperture_deg: float = 20.0,
                         n: int = 41) -> np.ndarray:
    """Pixel polyline (n, 2) in the image of every point a sonar (range, azimuth) may be.

    Points behind the camera are NaN, so a drawn line breaks there rather than
    joining the two visible ends across the image.
    """
    arc_sonar = elevation_arc(range_m, np.radians(azimuth_deg), vertical_aperture_deg, n)
    return project(sonar_to_camera.apply(arc_sonar), intrinsics)
