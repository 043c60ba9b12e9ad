"""Settings of the ZED2 stereo camera."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("camera", "ZED2 stereo camera", [
    Param("backend", str, "sim", "camera backend", choices=("sim", "uvc", "zed", "playback")),
    Param("resolution", str, "VGA", "ZED2 mode", choices=("2K", "FHD", "HD", "VGA"), device=True),
    Param("fps", int, 15, "frame rate", "fps", 1, 100, device=True),
    Param("exposure_percent", int, -1, "exposure (-1 automatic)", "%", -1, 100, device=True),
    Param("gain_percent", int, -1, "gain (-1 automatic)", "%", -1, 100, device=True),
    Param("device_index", int, 0, "UVC video device index", minimum=0, maximum=63),
    Param("calibration_file", str, "", "stereo calibration (SN<serial>.conf or our JSON); empty: built-in"),
    Param("playback_session", str, "", "session folder for the playback backend"),
    Param("playback_speed", float, 1.0, "playback speed (x real time; 0: as fast as possible)", "x", 0.0, 100.0),
    Param("playback_loop", bool, True, "restart playback at the end of the session"),
])
