"""sensors/zed: the ZED2 stereo camera, Qt-free.

- types.py        StereoFrame(index, left, right, stamp, metadata), CameraError, EndOfStream
- camera.py       StereoCamera ABC (validating public methods over _do_* hooks)
- backends.py     open_camera(backend, **options): sim, uvc, zed
- uvc.py          UVC side-by-side frames through OpenCV VideoCapture (device or video file)
- sdk.py          the ZED SDK through pyzed, when installed
- simulated.py    SimulatedStereoCamera, the live twin (the only module here that uses sim/)
- capture.py      CaptureThread(camera, callback) with counters
- exif.py         the frame's JPEG + EXIF metadata format (the recorder and the readers use it)
- calibration.py  factory SN<serial>.conf files and loading any calibration file; the model
                  itself (StereoCalibration, rectification) is geometry/stereo.py
The ZED2 modes are oaworkstation/specs.py; a recorded session played back as a camera is
recording/playback_camera.py; `oaw zed ...` is commands/zed.py.
"""
