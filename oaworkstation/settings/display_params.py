"""Display settings of the workstation (declared here so the core can validate them Qt-free)."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("display", "Display", [
    Param("sonar_colormap", str, "copper", "sonar colour map",
          choices=("gray", "copper", "viridis", "inferno", "jet", "ocean")),
    Param("sonar_gain", float, 1.0, "display gain of the sonar fan", minimum=0.1, maximum=10.0),
    Param("sonar_contrast", float, 1.0, "display contrast (gamma) of the sonar fan", minimum=0.1, maximum=5.0),
    Param("max_fps", float, 30.0, "screen refresh cap of the live panes", "Hz", 1.0, 120.0),
    Param("rectified", bool, False, "show rectified stereo images"),
])
