"""Settings of the 3-D model: the coarse model that grows live in the 3D view.

(The offline model's options are `oaw model`'s arguments; these are what the
workstation does during the dive.)
"""

from __future__ import annotations

from oaworkstation.settings.schema import Param, declare

SECTION = declare("model", "3-D model (live coarse model in the 3D view)", [
    Param("live", bool, True, "grow a coarse model from the stereo frames in the 3D view (needs a pose)"),
    Param("live_voxel_m", float, 0.02, "the coarse model's voxel size", "m", 0.005, 0.5),
    Param("live_period_s", float, 1.0, "fuse a frame at most this often", "s", 0.2, 60.0),
    Param("live_publish_s", float, 2.0, "extract and show the fused surface at most this often (its cost grows "
          "with the model)", "s", 0.2, 60.0),
])
