"""ZED SDK backend through pyzed (needs the vendor SDK and CUDA; not installable here).

Kept thin on purpose: it only maps the SDK's documented calls (Camera.open /
grab / retrieve_image / get_sensors_data / get_position / set_camera_settings)
onto the StereoCamera hooks, in the SDK's IMAGE coordinate system (x right,
y down, z forward = our OpenCV camera frame) and metres. The import is guarded:
without pyzed, constructing the camera raises CameraError saying so.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import CameraError, StereoFrame
from oaworkstation.timebase import Stamp

if TYPE_CHECKING:
    import pyzed.sl


def sdk_available() -> bool:
    try:
        import pyzed.sl  # noqa: F401
    except Exception:  # ImportError, or a broken CUDA runtime raising OSError
        return False
    return True


class ZedSdkCamera(StereoCamera):
    backend = "zed"

    def __init__(self, resolution: str = "VGA", fps: float = 15, *, tracking: bool = True,
                 serial_number: int | None = None, **kwargs: Any):
        try:
            import pyzed.sl as sl
        except Exception as exc:
            raise CameraError(f"the ZED SDK (pyzed) is not available: {exc}; use the 'uvc' backend") from None
        self._sl = sl
        super().__init__(resolution, fps, serial_number=serial_number, **kwargs)
        self.tracking = tracking
        self._zed: pyzed.sl.Camera | None = None  # opened by _do_open

    def _do_open(self) -> None:
        sl = self._sl
        init = sl.InitParameters()
        init.camera_resolution = {"2K": sl.RESOLUTION.HD2K, "FHD": sl.RESOLUTION.HD1080,
                                  "HD": sl.RESOLUTION.HD720, "VGA": sl.RESOLUTION.VGA}[self.resolution]
        init.camera_fps = int(self.fps)
        init.coordinate_units = sl.UNIT.METER
        init.coordinate_system = sl.COORDINATE_SYSTEM.IMAGE
        init.depth_mode = sl.DEPTH_MODE.PERFORMANCE if self.tracking else sl.DEPTH_MODE.NONE
        if self.serial_number:
            init.set_from_serial_number(int(self.serial_number))
        zed = sl.Camera()
        err = zed.open(init)
        if err != sl.ERROR_CODE.SUCCESS:
            raise CameraError(f"ZED SDK open failed: {err}")
        self.serial_number = int(zed.get_camera_information().serial_number)
        if self.tracking:
            err = zed.enable_positional_tracking(sl.PositionalTrackingParameters())
            if err != sl.ERROR_CODE.SUCCESS:
                zed.close()
                raise CameraError(f"ZED SDK positional tracking failed: {err}")
        self._zed = zed
        self._left, self._right = sl.Mat(), sl.Mat()
        self._sensors, self._pose = sl.SensorsData(), sl.Pose()
        self._runtime = sl.RuntimeParameters()
        self._do_set({"exposure_percent": self.exposure_percent, "gain_percent": self.gain_percent})

    def _do_close(self) -> None:
        if self._zed is not None:
            self._zed.close()
            self._zed = None

    def _do_set(self, settings: dict) -> dict:
        sl = self._sl
        if self._zed is not None:
            exp, gain = settings.get("exposure_percent"), settings.get("gain_percent")
            if exp is not None or gain is not None:
                if (exp if exp is not None else self.exposure_percent) < 0:
                    self._zed.set_camera_settings(sl.VIDEO_SETTINGS.AEC_AGC, 1)
                else:
                    self._zed.set_camera_settings(sl.VIDEO_SETTINGS.EXPOSURE, int(exp if exp is not None else
                                                                                   self.exposure_percent))
                    self._zed.set_camera_settings(sl.VIDEO_SETTINGS.GAIN, int(gain if gain is not None and gain >= 0
                                                                               else 50))
        return settings

    def _do_grab(self, timeout: float) -> StereoFrame | None:
        sl = self._sl
        assert self._zed is not None  # grab() runs only while open
        err = self._zed.grab(self._runtime)  # blocks for at most one frame period
        stamp = Stamp(time.monotonic_ns(), time.time_ns())
        if err != sl.ERROR_CODE.SUCCESS:
            return None
        self._zed.retrieve_image(self._left, sl.VIEW.LEFT)
        self._zed.retrieve_image(self._right, sl.VIEW.RIGHT)
        left = np.ascontiguousarray(self._left.get_data()[:, :, :3])  # BGRA -> BGR
        right = np.ascontiguousarray(self._right.get_data()[:, :, :3])
        fields: dict[str, Any] = {"device_timestamp_ns": int(self._zed.get_timestamp(
            sl.TIME_REFERENCE.IMAGE).get_nanoseconds())}
        if self._zed.get_sensors_data(self._sensors, sl.TIME_REFERENCE.IMAGE) == sl.ERROR_CODE.SUCCESS:
            imu = self._sensors.get_imu_data()
            fields["imu"] = {
                "orientation_xyzw": list(imu.get_pose().get_orientation().get()),
                "linear_acceleration_mps2": list(imu.get_linear_acceleration()),
                "angular_velocity_radps": list(np.radians(imu.get_angular_velocity())),  # SDK gives deg/s
            }
            temp = self._sensors.get_temperature_data()
            fields["temperatures_c"] = {name: float(temp.get(loc)) for name, loc in (
                ("imu", sl.SENSOR_LOCATION.IMU), ("left", sl.SENSOR_LOCATION.ONBOARD_LEFT),
                ("right", sl.SENSOR_LOCATION.ONBOARD_RIGHT))}
        if self.tracking:
            state = self._zed.get_position(self._pose, sl.REFERENCE_FRAME.WORLD)
            if state == sl.POSITIONAL_TRACKING_STATE.OK:
                fields["sdk_pose"] = {"camera_to_world": self._pose.pose_data(sl.Transform()).m.tolist(),
                                      "source": "zed-sdk", "frame": "SDK world at tracking start"}
        exposure_pct = self._zed.get_camera_settings(sl.VIDEO_SETTINGS.EXPOSURE)
        if isinstance(exposure_pct, tuple):  # SDK >= 4 returns (err, value)
            exposure_pct = exposure_pct[-1]
        fields["exposure"] = self.exposure_metadata(float(exposure_pct) / 100.0 / self.fps)
        return self._make_frame(left, right, stamp, **fields)
