"""Settings of the opto-acoustic calibration."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("calibration", "Opto-acoustic calibration", [
    Param("sigma_range_m", float, 0.004, "a-priori range sigma", "m", 1e-5, 1.0),
    Param("sigma_azimuth_deg", float, 0.3, "a-priori azimuth sigma", "deg", 1e-4, 10.0),
    Param("sigma_xyz_m", float, 0.003, "a-priori target coordinate sigma", "m", 1e-5, 1.0),
    Param("vertical_aperture_deg", float, 20.0, "sonar vertical aperture", "deg", 1.0, 60.0),
    Param("fix_scale", bool, False, "fix the scale to 1"),
    Param("camera_frame", str, "opencv", "camera frame convention", choices=("opencv", "photogrammetric")),
    Param("sync_tolerance_s", float, 0.050, "max sonar-stereo time difference of a pair", "s", 0.001, 1.0),
    Param("stations_only", bool, True, "use only pairs where the vehicle is still"),
    Param("critical_w", float, 3.29, "w-test critical value (Baarda; 3.29 = alpha 0.001)", "", 1.0, 10.0),
    Param("bound_elevations", bool, True, "hold the estimated elevations inside the vertical aperture"),
    Param("estimate_clock_offset", bool, False,
          "estimate the sonar-camera clock offset from the pings while the vehicle moves (they join the calibration)"),
    Param("plate_echo", bool, False,
          "add the plate's echo onset per beam (the sonar's tilt over the known plate) to the adjustment"),
])
