"""sensors/zed: the ZED2 stereo camera, Qt-free.

- types.py        StereoFrame(index, left, right, stamp, metadata), CameraError, EndOfStream, ZED2 modes
- camera.py       StereoCamera ABC (validating public methods over _do_* hooks), open_camera(backend, **options)
- uvc.py          UVC side-by-side frames through OpenCV VideoCapture (device or video file)
- playback.py     a recorded session as a camera (real speed x N, or as fast as possible)
- sdk.py          the ZED SDK through pyzed, when installed
- simulated.py    SimulatedStereoCamera (live twin) and record_simulated (oaw simulate)
- capture.py      CaptureThread(camera, callback) with counters
- calibration.py  SN<serial>.conf, our calibration JSON, StereoCalibration, cached rectification maps
- cli.py          oaw zed info | frames | rebuild-index | record
Recording (JPEG + EXIF, writer pool, session reader) lives in oaworkstation/recording.
"""
