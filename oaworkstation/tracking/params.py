"""Settings of pilot assist: detection, obstacle profile and warning, tracking, guidance.

Declared in the one settings schema (the GUI's parameter table is generated
from it); ``configs_from_settings`` turns a Settings mapping into the
processing's frozen config records.
"""

from __future__ import annotations

from typing import Any, Mapping

from oaworkstation.settings.schema import Param, declare
from oaworkstation.tracking.detection import DetectorConfig
from oaworkstation.tracking.profile import ProfileConfig, WarningConfig
from oaworkstation.tracking.tracker import TrackerConfig

_D, _P, _W, _T = DetectorConfig(), ProfileConfig(), WarningConfig(), TrackerConfig()

SECTION = declare("tracking", "Pilot assist (sonar detection and tracking)", [
    Param("pfa", float, _D.pfa, "CFAR false-alarm probability per cell", "", 1e-9, 1e-3),
    Param("guard_bins", int, _D.guard_bins, "CFAR guard cells along range (pooled bins)", "", 0, 64),
    Param("guard_beams", int, _D.guard_beams, "CFAR guard cells across beams", "", 0, 64),
    Param("train_bins", int, _D.train_bins, "CFAR training cells along range (pooled bins)", "", 1, 128),
    Param("train_beams", int, _D.train_beams, "CFAR training cells across beams", "", 1, 128),
    Param("min_range_m", float, _D.min_range_m, "ignore returns nearer than this (near-field ringing)", "m",
          0.0, 20.0),
    Param("min_snr_db", float, _D.min_snr_db, "a detection's peak above its local background", "dB", 0.0, 60.0),
    Param("edge_ratio_db", float, _P.edge_ratio_db, "obstacle profile: leading-edge step", "dB", 1.0, 40.0),
    Param("sector_deg", float, _W.sector_deg, "collision warning: half-width of the heading sector", "deg",
          1.0, 90.0),
    Param("warn_distance_m", float, _W.distance_m, "collision warning: nearer than this", "m", 0.1, 50.0),
    Param("warn_time_s", float, _W.time_to_contact_s, "collision warning: time to contact under this", "s",
          0.0, 120.0),
    Param("process_noise", float, _T.process_noise, "tracker: white-acceleration density", "m^2/s^3",
          1e-6, 10.0),
    Param("gate_probability", float, _T.gate_probability, "tracker: chi-square gate probability", "", 0.5,
          0.999999),
    Param("confirm_hits", int, _T.confirm_hits, "tracker: M of N to confirm (M)", "", 1, 50),
    Param("confirm_window", int, _T.confirm_window, "tracker: M of N to confirm (N)", "", 1, 50),
    Param("delete_after_s", float, _T.delete_after_s, "tracker: in-view misses before deletion", "s", 0.1, 600.0),
    Param("max_out_of_view_s", float, _T.max_out_of_view_s, "tracker: out of view before deletion", "s", 1.0,
          3600.0),
    Param("init_snr_db", float, _T.init_snr_db, "tracker: SNR a detection needs to start a track", "dB", 0.0,
          60.0),
    Param("steady_pd", float, _T.steady_pd, "tracker: confirmation test, a real echo's detection rate", "", 0.05,
          0.999),
    Param("intermittent_pd", float, _T.intermittent_pd,
          "tracker: confirmation test, a fluctuating scatterer's rate (fish, speckle)", "", 0.01, 0.99),
    Param("snr_drop_db", float, _T.snr_drop_db, "tracker: a detection this much weaker than a track's echo is "
          "not its echo", "dB", 1.0, 60.0),
    Param("live", bool, True, "run pilot assist on every live sonar ping (detections and tracks on the fan)"),
    Param("optical_range_m", float, 2.0, "guidance: the camera sees the target nearer than this", "m", 0.1, 20.0),
])


def configs_from_settings(settings: Mapping[str, Any] | None = None) -> tuple[DetectorConfig, ProfileConfig,
                                                                               WarningConfig, TrackerConfig]:
    """Frozen configs from ``settings["tracking.*"]`` (defaults where a key is missing)."""
    def get(name: str, default):
        if settings is None:
            return default
        try:
            return settings[f"tracking.{name}"]
        except KeyError:
            return default

    det = DetectorConfig(pfa=get("pfa", _D.pfa), guard_bins=get("guard_bins", _D.guard_bins),
                         guard_beams=get("guard_beams", _D.guard_beams), train_bins=get("train_bins", _D.train_bins),
                         train_beams=get("train_beams", _D.train_beams), min_range_m=get("min_range_m", _D.min_range_m),
                         min_snr_db=get("min_snr_db", _D.min_snr_db))
    prof = ProfileConfig(edge_ratio_db=get("edge_ratio_db", _P.edge_ratio_db))
    warn = WarningConfig(sector_deg=get("sector_deg", _W.sector_deg), distance_m=get("warn_distance_m", _W.distance_m),
                         time_to_contact_s=get("warn_time_s", _W.time_to_contact_s))
    trk = TrackerConfig(process_noise=get("process_noise", _T.process_noise),
                        gate_probability=get("gate_probability", _T.gate_probability),
                        confirm_hits=get("confirm_hits", _T.confirm_hits),
                        confirm_window=get("confirm_window", _T.confirm_window),
                        delete_after_s=get("delete_after_s", _T.delete_after_s),
                        max_out_of_view_s=get("max_out_of_view_s", _T.max_out_of_view_s),
                        init_snr_db=get("init_snr_db", _T.init_snr_db), steady_pd=get("steady_pd", _T.steady_pd),
                        intermittent_pd=get("intermittent_pd", _T.intermittent_pd),
                        snr_drop_db=get("snr_drop_db", _T.snr_drop_db))
    return det, prof, warn, trk
