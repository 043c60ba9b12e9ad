"""Settings of live SLAM (the workstation's pose source when no SDK pose is there)."""

from __future__ import annotations

from oaworkstation.settings.schema import Param, declare

SECTION = declare("slam", "Live SLAM (open stereo visual SLAM on the live frames)", [
    Param("live", bool, True, "run SLAM on the live stereo frames (off the UI thread, at the rate it keeps)"),
])
