"""Display settings of the workstation (declared here so the core can validate them Qt-free)."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("display", "Display", [
    Param("sonar_colormap", str, "oculus", "sonar colour map",
          choices=("oculus", "gray", "copper", "viridis", "inferno", "magma", "plasma", "jet", "bone", "hot",
                   "ocean")),
    Param("sonar_gain", float, 1.0, "display gain of the sonar fan", minimum=0.1, maximum=10.0),
    Param("sonar_contrast", float, 1.0, "display contrast (gamma) of the sonar fan", minimum=0.1, maximum=5.0),
    Param("max_fps", float, 30.0, "screen refresh cap of the live panes", "Hz", 1.0, 120.0),
    Param("rectified", bool, False, "show rectified stereo images"),
    Param("candidates", bool, True, "detect target candidates automatically (sonar and stereo, about 1 Hz)"),
    Param("candidates_at_stations_only", bool, True,
          "propose sonar echo candidates only while the vehicle holds still (telemetry under 5 cm/s and 3 deg/s for "
          "0.5 s); without telemetry always"),
    Param("render_3d", bool, True, "render the 3D pose viewer (open3d offscreen renderer)"),
    Param("render_3d_max_hz", float, 1.0, "3D view renders of scene changes at most this often (a CPU render "
          "takes 100-200 ms; dragging the view is not held back); 0: as fast as the renderer goes", "Hz", 0.0,
          30.0),
    Param("opto_acoustic_calibration", str, "",
          "calibration.json of an opto-acoustic calibration; empty: none until the wizard solves one"),
])
