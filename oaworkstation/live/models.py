"""Qt-free application state that the panes observe (napari-style model/view split).

Nothing here imports Qt: logic is testable without a display and never calls a
widget. Panes subscribe to a model and redraw on notification; device workers
push data into the models from their threads (models are thread-safe where a
device thread writes to them).
"""

from __future__ import annotations

import math
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from oaworkstation.settings.schema import Param, SettingsError, schema


class Observable:
    """A minimal observer list: subscribe(cb) returns an unsubscribe function."""

    def __init__(self) -> None:
        self._observers: list[Callable[..., None]] = []

    def subscribe(self, callback: Callable[..., None]) -> Callable[[], None]:
        self._observers.append(callback)
        return lambda: self._observers.remove(callback) if callback in self._observers else None

    def notify(self, *args: Any) -> None:
        for cb in list(self._observers):
            cb(*args)


# ---------------------------------------------------------------------------
# Latest-value slot: device thread -> display (drops stale frames, counts them)
# ---------------------------------------------------------------------------
class LatestSlot:
    """Holds only the newest item for display; counts what the display skipped.

    ``put`` is called from a device thread for every frame and returns True when
    the consumer should be woken (nothing was pending), so a burst of frames
    produces one wake-up, not a flood of queued events on the UI thread.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Any = None
        self._pending = False
        self.received = 0
        self.taken = 0
        self.skipped = 0

    def put(self, item: Any) -> bool:
        with self._lock:
            self.received += 1
            if self._pending:
                self.skipped += 1
            wake = not self._pending
            self._item = item
            self._pending = True
            return wake

    def take(self) -> Any:
        """The newest item (None if nothing new since the last take)."""
        with self._lock:
            if not self._pending:
                return None
            self._pending = False
            self.taken += 1
            return self._item

    @property
    def pending(self) -> bool:
        return self._pending

    def peek(self) -> Any:
        return self._item


class RateMeter:
    """Event rate over a sliding window (for the HUD and the benchmark)."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: list[float] = []
        self.count = 0

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._times.append(now)
        self.count += 1
        cut = now - self.window_s
        while self._times and self._times[0] < cut:
            self._times.pop(0)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        times = [t for t in self._times if t >= now - self.window_s]
        if len(times) < 2:
            return 0.0
        span = times[-1] - times[0]
        return (len(times) - 1) / span if span > 0 else 0.0


# ---------------------------------------------------------------------------
# Device health (HUD, log panel)
# ---------------------------------------------------------------------------
@dataclass
class DeviceHealth:
    name: str
    state: str = "stopped"  # starting | live | lost | stopped | not available | error
    rate_hz: float = 0.0
    frames: int = 0
    drops: int = 0
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.state == "live"


class HealthModel(Observable):
    """Per-device link state, rate and drop count; notifies (name, DeviceHealth)."""

    def __init__(self) -> None:
        super().__init__()
        self.devices: dict[str, DeviceHealth] = {}

    def update(self, name: str, **fields: Any) -> DeviceHealth:
        h = self.devices.setdefault(name, DeviceHealth(name))
        for k, v in fields.items():
            if hasattr(h, k):
                setattr(h, k, v)
            else:
                h.extra[k] = v
        self.notify(name, h)
        return h


class LogModel(Observable):
    """Application log lines (level, text, wall time); notifies each new line."""

    def __init__(self, max_lines: int = 2000) -> None:
        super().__init__()
        self.lines: list[tuple[float, str, str]] = []
        self.max_lines = max_lines

    def log(self, level: str, text: str) -> None:
        item = (time.time(), level, text)
        self.lines.append(item)
        del self.lines[:-self.max_lines]
        self.notify(item)

    def info(self, text: str) -> None:
        self.log("INFO", text)

    def warning(self, text: str) -> None:
        self.log("WARNING", text)

    def error(self, text: str) -> None:
        self.log("ERROR", text)


# ---------------------------------------------------------------------------
# Parameter table
# ---------------------------------------------------------------------------
@dataclass
class ParamRow:
    key: str
    section: str
    param: Param
    value: Any = None  # the value in the settings store
    device_value: Any = None  # the value read back from the device (None: not read)
    pending: Any = None  # an edited, validated value not yet sent
    has_pending: bool = False
    status: str = ""  # "", "pending", "sending", "confirmed", "error"
    message: str = ""

    @property
    def display_value(self) -> Any:
        if self.has_pending:
            return self.pending
        return self.device_value if self.device_value is not None else self.value


def text_to_value(param: Param, text: str) -> Any:
    """Parse an edited cell for a parameter; raises SettingsError naming the key."""
    return param.validate(text.strip() if isinstance(text, str) else text)


class ParameterModel(Observable):
    """The rows of the parameter table, generated from the settings schema.

    Device rows (``Param.device``) show the value read back from the device;
    edits are validated by type and range at once and held as pending until
    ``send``. Extra rows (the vehicle's MAVLink parameters) are added from the
    device's read-back. Notifies ``(key,)`` on every row change, ``()`` on a
    structural change.
    """

    VEHICLE_SECTION = "ardusub"

    def __init__(self, settings) -> None:
        super().__init__()
        self.settings = settings
        self.rows: dict[str, ParamRow] = {}
        self.section_titles: dict[str, str] = {}
        for section in schema().values():
            self.section_titles[section.name] = section.title
            for p in section.params:
                key = f"{section.name}.{p.name}"
                self.rows[key] = ParamRow(key, section.name, p, value=settings.get(key))
        self.section_titles[self.VEHICLE_SECTION] = "Vehicle parameters (MAVLink)"
        self._lock = threading.RLock()

    def keys(self) -> list[str]:
        return list(self.rows)

    def row(self, key: str) -> ParamRow:
        try:
            return self.rows[key]
        except KeyError:
            raise SettingsError(f"{key}: no such parameter in the table") from None

    def edit(self, key: str, text: Any) -> Any:
        """Validate an edit; on success it becomes pending (raises SettingsError otherwise)."""
        row = self.row(key)
        try:
            value = text_to_value(row.param, text)
        except SettingsError as exc:
            row.status, row.message = "error", str(exc).replace(row.param.name, key, 1)
            self.notify(key)
            raise SettingsError(row.message) from None
        row.pending, row.has_pending = value, True
        row.status, row.message = "pending", "edited, not sent"
        self.notify(key)
        return value

    def discard(self) -> None:
        for row in self.rows.values():
            if row.has_pending:
                row.has_pending, row.pending, row.status, row.message = False, None, "", ""
                self.notify(row.key)

    def pending(self) -> dict[str, Any]:
        return {k: r.pending for k, r in self.rows.items() if r.has_pending}

    def mark_sending(self, keys: Iterable[str]) -> None:
        for k in keys:
            row = self.rows[k]
            row.status, row.message = "sending", "sent, waiting for confirmation"
            self.notify(k)

    def result(self, key: str, ok: bool, message: str, confirmed_value: Any = None) -> None:
        """A device's answer to a sent value: confirmation (with its value) or error."""
        with self._lock:
            row = self.rows.get(key)
            if row is None:
                return
            if ok:
                value = row.pending if confirmed_value is None else confirmed_value
                row.value = value
                if row.param.device or row.section == self.VEHICLE_SECTION:
                    row.device_value = value
                row.status, row.message = "confirmed", message or "confirmed"
                row.has_pending, row.pending = False, None
            else:
                row.status, row.message = "error", message or "rejected"
        self.notify(key)

    def read_back(self, values: dict[str, Any]) -> None:
        """Current values reported by a device/module (keys 'section.name')."""
        structural = False
        with self._lock:
            for key, value in values.items():
                row = self.rows.get(key)
                if row is None:
                    section, _, name = key.partition(".")
                    if section != self.VEHICLE_SECTION:
                        continue
                    p = Param(name, float, value, "vehicle parameter (MAVLink PARAM_VALUE)", device=True)
                    row = self.rows[key] = ParamRow(key, section, p)
                    structural = True
                row.device_value = value
        if structural:
            self.notify()
        for key in values:
            if key in self.rows:
                self.notify(key)

    def settings_changed(self, key: str, value: Any) -> None:
        row = self.rows.get(key)
        if row is not None:
            row.value = value
            self.notify(key)

    def by_section(self) -> dict[str, list[ParamRow]]:
        out: dict[str, list[ParamRow]] = {}
        for row in self.rows.values():
            out.setdefault(row.section, []).append(row)
        return out


# ---------------------------------------------------------------------------
# Telemetry
# ---------------------------------------------------------------------------
class TelemetryModel(Observable):
    """The latest vehicle state (a sensors.mavlink VehicleState or a dict)."""

    FIELDS = ("mode", "armed", "roll_deg", "pitch_deg", "yaw_deg", "heading_deg", "depth_m", "battery_v")

    def __init__(self) -> None:
        super().__init__()
        self.state: dict[str, Any] = {}
        self.meter = RateMeter()

    def update(self, state: Any) -> None:
        if not isinstance(state, dict):
            state = {k: getattr(state, k) for k in dir(state)
                     if not k.startswith("_") and not callable(getattr(state, k, None))}
        self.state = state
        self.meter.tick()
        self.notify(state)


# ---------------------------------------------------------------------------
# Marks (click-to-mark and candidates) shared by sonar and stereo panes
# ---------------------------------------------------------------------------
@dataclass
class RecordingStatus:
    recording: bool = False
    root: str = ""
    elapsed_s: float = 0.0
    frames: dict = field(default_factory=dict)  # sensor -> count written
    drops: dict = field(default_factory=dict)  # sensor -> count dropped
    bytes_written: int = 0
    disk_rate_mb_s: float = 0.0
    free_mb: float = float("nan")
    low_disk: bool = False
    message: str = ""


class RecordingModel(Observable):
    def __init__(self) -> None:
        super().__init__()
        self.status = RecordingStatus()

    def update(self, status: RecordingStatus) -> None:
        self.status = status
        self.notify(status)


# ---------------------------------------------------------------------------
# 3D scene and its camera (orbit / pan / zoom maths, Qt-free)
# ---------------------------------------------------------------------------
@dataclass
class OrbitCamera:
    """A turntable camera about a centre: azimuth/elevation in degrees, distance in m."""

    center: np.ndarray = field(default_factory=lambda: np.array([1.1, 0.75, 0.0]))
    azimuth_deg: float = -60.0
    elevation_deg: float = 35.0
    distance_m: float = 3.5
    fov_deg: float = 60.0

    def eye(self) -> np.ndarray:
        a, e = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        return np.asarray(self.center, float) + self.distance_m * d

    def up(self) -> np.ndarray:
        return np.array([0.0, 0.0, 1.0])

    def orbit(self, dx_px: float, dy_px: float, deg_per_px: float = 0.4) -> None:
        self.azimuth_deg = (self.azimuth_deg - dx_px * deg_per_px) % 360.0
        self.elevation_deg = float(np.clip(self.elevation_deg + dy_px * deg_per_px, -89.0, 89.0))

    def pan(self, dx_px: float, dy_px: float, height_px: float) -> None:
        """Move the centre in the view plane so the scene follows the mouse."""
        eye = self.eye()
        forward = np.asarray(self.center, float) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up())
        right /= max(np.linalg.norm(right), 1e-9)
        up = np.cross(right, forward)
        m_per_px = 2 * self.distance_m * math.tan(math.radians(self.fov_deg) / 2) / max(height_px, 1)
        self.center = np.asarray(self.center, float) - right * dx_px * m_per_px + up * dy_px * m_per_px

    def zoom(self, steps: float) -> None:
        self.distance_m = float(np.clip(self.distance_m * (0.9 ** steps), 0.05, 100.0))

    def key(self) -> tuple:
        return (tuple(np.round(self.center, 6)), round(self.azimuth_deg, 4), round(self.elevation_deg, 4),
                round(self.distance_m, 5), self.fov_deg)


class SceneModel(Observable):
    """What the 3D viewer shows, in world coordinates (ENU pool frame).

    ``version`` increases on every change so the renderer re-renders only on
    demand (scene changed or view moved), not for every sensor frame.
    """

    MAX_TRAJECTORY = 2000

    def __init__(self) -> None:
        super().__init__()
        self.version = 0
        self.points: np.ndarray = np.zeros((0, 3))
        self.point_colors: np.ndarray | None = None
        self.camera_poses: list[np.ndarray] = []  # camera_to_world 4x4 (keyframes)
        self.current_pose: np.ndarray | None = None  # camera_to_world 4x4
        self.trajectory: list[np.ndarray] = []  # camera positions in world
        self.targets: np.ndarray = np.zeros((0, 3))
        self.fan_footprint: np.ndarray = np.zeros((0, 3))  # closed polyline in world
        self.plate: np.ndarray = np.zeros((0, 3))  # closed polyline (plate outline)
        self.tracks: np.ndarray = np.zeros((0, 3))  # confirmed sonar tracks in world
        self.track_ids: list[int] = []
        self.selected_track: int | None = None  # the guidance target, highlighted
        self.model_points: np.ndarray = np.zeros((0, 3))  # the live coarse model (world)
        self.model_colors: np.ndarray = np.zeros((0, 3))
        self.slam_trajectory: np.ndarray = np.zeros((0, 3))  # live SLAM: keyframe positions, then the current
        self.slam_points: np.ndarray = np.zeros((0, 3))      # live SLAM's sparse cloud
        self.ghost_stations: list[np.ndarray] = []  # planned calibration stations: camera_to_world 4x4
        self.ghost_fans: list[np.ndarray] = []  # their sonar fans' footprints in world (closed polylines)
        self._lock = threading.Lock()
        self._batch_depth = 0  # batch() is for the UI thread, which makes the scene's changes
        self._batch_changed = False

    def _changed(self) -> None:
        self.version += 1
        if self._batch_depth:
            self._batch_changed = True
        else:
            self.notify(self.version)

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Changes inside notify once at the end: the pose and the tracks of one tick are one
        re-render, not two (each costs 100+ ms of the renderer's CPU)."""
        self._batch_depth += 1
        try:
            yield
        finally:
            self._batch_depth -= 1
            if not self._batch_depth and self._batch_changed:
                self._batch_changed = False
                self.notify(self.version)

    def set_static(self, *, targets: np.ndarray | None = None, plate: np.ndarray | None = None,
                   points: np.ndarray | None = None, point_colors: np.ndarray | None = None) -> None:
        with self._lock:
            if targets is not None:
                self.targets = np.asarray(targets, float).reshape(-1, 3)
            if plate is not None:
                self.plate = np.asarray(plate, float).reshape(-1, 3)
            if points is not None:
                self.points = np.asarray(points, float).reshape(-1, 3)
                self.point_colors = point_colors
        self._changed()

    def set_pose(self, camera_to_world: np.ndarray, fan_footprint_world: np.ndarray | None = None,
                 min_step_m: float = 0.01) -> bool:
        """A new current camera pose; returns False (no re-render) if it barely moved."""
        m = np.asarray(camera_to_world, float)
        with self._lock:
            if self.current_pose is not None:
                dt = np.linalg.norm(m[:3, 3] - self.current_pose[:3, 3])
                dr = np.linalg.norm(m[:3, :3] - self.current_pose[:3, :3])
                if dt < min_step_m and dr < 0.01:
                    return False
            self.current_pose = m
            self.trajectory.append(m[:3, 3].copy())
            del self.trajectory[:-self.MAX_TRAJECTORY]
            if fan_footprint_world is not None:
                self.fan_footprint = np.asarray(fan_footprint_world, float)
        self._changed()
        return True

    def set_tracks(self, positions_world: np.ndarray, ids: Iterable[int], selected: int | None = None,
                   min_step_m: float = 0.02) -> bool:
        """Confirmed tracks in world; returns False (no re-render) when the ids, the target and
        every position are as before within ``min_step_m`` (a steady track jitters by millimetres)."""
        pos = np.asarray(positions_world, float).reshape(-1, 3)
        ids = [int(i) for i in ids]
        if len(ids) != len(pos):
            raise ValueError(f"set_tracks: {len(ids)} ids for {len(pos)} positions")
        with self._lock:
            if (ids == self.track_ids and selected == self.selected_track
                    and (not len(pos) or float(np.max(np.linalg.norm(pos - self.tracks, axis=1))) < min_step_m)):
                return False
            self.tracks, self.track_ids, self.selected_track = pos, ids, selected
        self._changed()
        return True

    def set_sonar_tracks(self, xy_sonar: np.ndarray, ids: Iterable[int], selected: int | None,
                         sonar_to_camera: np.ndarray, min_step_m: float = 0.02) -> bool:
        """Tracks given in the sonar plane (x right, y forward, metres), placed in world through
        the current camera pose and the sonar mount: ``camera_to_world @ sonar_to_camera``.

        The sonar measures no elevation: the tracks are put at zero elevation, as the tracker
        assumes. Without a current pose nothing can be placed (returns False, tracks cleared).
        """
        xy = np.asarray(xy_sonar, float).reshape(-1, 2)
        with self._lock:
            pose = self.current_pose
        if pose is None:
            return self.set_tracks(np.zeros((0, 3)), [], None)
        sonar_to_world = pose @ np.asarray(sonar_to_camera, float)
        pts = np.c_[xy, np.zeros(len(xy))] @ sonar_to_world[:3, :3].T + sonar_to_world[:3, 3]
        return self.set_tracks(pts, ids, selected, min_step_m)

    def set_model_cloud(self, points_world: np.ndarray, colors: np.ndarray) -> None:
        """The live coarse model's newest cloud (replaces the previous one)."""
        pts = np.asarray(points_world, float).reshape(-1, 3)
        cols = np.asarray(colors, float).reshape(-1, 3)
        if len(cols) != len(pts):
            raise ValueError(f"set_model_cloud: {len(cols)} colours for {len(pts)} points")
        with self._lock:
            self.model_points, self.model_colors = pts, cols
        self._changed()

    def set_slam(self, positions_world: np.ndarray, points_world: np.ndarray | None = None) -> None:
        """Live SLAM's estimated trajectory (keyframe positions, then the current one) and,
        when given, its sparse cloud."""
        pos = np.asarray(positions_world, float).reshape(-1, 3)
        with self._lock:
            self.slam_trajectory = pos
            if points_world is not None:
                self.slam_points = np.asarray(points_world, float).reshape(-1, 3)
        self._changed()

    def set_ghost_stations(self, camera_to_world: Iterable[np.ndarray],
                           fan_footprints_world: Iterable[np.ndarray] | None = None) -> None:
        """The calibration planner's next stations, drawn as ghost vehicles (first = next to fly);
        an empty list clears them."""
        poses = [np.asarray(m, float).reshape(4, 4) for m in camera_to_world]
        fans = [np.asarray(f, float).reshape(-1, 3) for f in (fan_footprints_world or [])]
        if fans and len(fans) != len(poses):
            raise ValueError(f"set_ghost_stations: {len(fans)} fans for {len(poses)} stations")
        with self._lock:
            self.ghost_stations, self.ghost_fans = poses, fans
        self._changed()

    def add_keyframe(self, camera_to_world: np.ndarray) -> None:
        with self._lock:
            self.camera_poses.append(np.asarray(camera_to_world, float))
        self._changed()

    def snapshot(self) -> dict:
        """A consistent copy for the render thread."""
        with self._lock:
            return {
                "version": self.version,
                "points": self.points.copy(),
                "point_colors": None if self.point_colors is None else np.array(self.point_colors),
                "camera_poses": [p.copy() for p in self.camera_poses],
                "current_pose": None if self.current_pose is None else self.current_pose.copy(),
                "trajectory": np.array(self.trajectory).reshape(-1, 3),
                "targets": self.targets.copy(),
                "fan_footprint": self.fan_footprint.copy(),
                "plate": self.plate.copy(),
                "tracks": self.tracks.copy(),
                "track_ids": list(self.track_ids),
                "selected_track": self.selected_track,
                "model_points": self.model_points.copy(),
                "model_colors": self.model_colors.copy(),
                "slam_trajectory": self.slam_trajectory.copy(),
                "slam_points": self.slam_points.copy(),
                "ghost_stations": [p.copy() for p in self.ghost_stations],
                "ghost_fans": [f.copy() for f in self.ghost_fans],
            }
