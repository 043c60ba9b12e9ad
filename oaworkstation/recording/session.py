"""The session folder: a manifest (session.json) and the reader the pipelines use.

Layout (each sensor adds its files; names are fixed so tools agree):
    session.json                      manifest (this module)
    ground_truth/world.json           simulated sessions only
    ground_truth/trajectory.csv
    stereo/left/NNNNNN.jpg, stereo/right/NNNNNN.jpg, stereo/index.csv
    sonar/sonar.oculus
    telemetry/telemetry.tlog
    marks.json                        target marks (calibration)

Live data, a recorded session and a simulated session look the same to the
pipelines: they read through :class:`Session`.
"""

from __future__ import annotations

import json
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from oaworkstation import __version__
from oaworkstation.fileio import write_json_atomic
from oaworkstation.timebase import SessionEpoch

SESSION_SCHEMA_VERSION = 1
MANIFEST = "session.json"


class SessionError(Exception):
    """A session folder that cannot be read or written; the message names the file."""


class SessionWriter:
    """Creates a session folder and keeps its manifest current (atomic rewrites)."""

    def __init__(self, root: str | Path, *, source: str = "live", epoch: SessionEpoch | None = None,
                 calibration: dict | None = None, overwrite: bool = False, extra: dict | None = None):
        self.root = Path(root)
        if (self.root / MANIFEST).exists() and not overwrite:
            raise SessionError(f"{self.root / MANIFEST}: a session already exists here")
        self.root.mkdir(parents=True, exist_ok=True)
        self.epoch = epoch or SessionEpoch.now()
        self.manifest: dict[str, Any] = {
            "schema_version": SESSION_SCHEMA_VERSION,
            "created": datetime.fromtimestamp(self.epoch.wall_ns / 1e9, timezone.utc).isoformat(),
            "software": {"name": "oaworkstation", "version": __version__},
            "source": source,
            "epoch": {"monotonic_ns": self.epoch.monotonic_ns, "wall_ns": self.epoch.wall_ns},
            "sensors": {},
            "calibration": calibration,
        }
        if extra:
            self.manifest.update(extra)
        self.save()

    def path(self, *parts: str) -> Path:
        p = self.root.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def add_sensor(self, name: str, kind: str, files: dict[str, str], **info: Any) -> None:
        """Register a sensor's files (paths relative to the session root) in the manifest."""
        self.manifest["sensors"][name] = {"kind": kind, "files": dict(files), **info}
        self.save()

    def update(self, **fields: Any) -> None:
        self.manifest.update(fields)
        self.save()

    def save(self) -> None:
        write_json_atomic(self.root / MANIFEST, self.manifest)

    def finish(self) -> None:
        self.manifest["finished"] = datetime.now(timezone.utc).isoformat()
        self.save()


class Session:
    """Read access to a session folder, for every pipeline."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise SessionError(f"{path}: not a session (no {MANIFEST})")
        try:
            self.manifest = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SessionError(f"{path}: unreadable manifest: {exc}") from None
        version = self.manifest.get("schema_version")
        if not isinstance(version, int) or version > SESSION_SCHEMA_VERSION:
            raise SessionError(f"{path}: schema_version {version!r} is newer than this software reads "
                               f"({SESSION_SCHEMA_VERSION}); upgrade oaworkstation")
        ep = self.manifest.get("epoch") or {}
        self.epoch = SessionEpoch(int(ep.get("monotonic_ns", 0)), int(ep.get("wall_ns", 0)))

    @property
    def sensors(self) -> dict[str, dict]:
        return self.manifest.get("sensors", {})

    def has(self, sensor: str) -> bool:
        return sensor in self.sensors

    def file(self, sensor: str, role: str) -> Path:
        try:
            rel = self.sensors[sensor]["files"][role]
        except KeyError:
            raise SessionError(f"{self.root / MANIFEST}: no {role!r} file for sensor {sensor!r}") from None
        return self.root / rel

    def time_s(self, monotonic_ns: int) -> float:
        """Seconds since the session start of a host monotonic stamp."""
        return (monotonic_ns - self.epoch.monotonic_ns) * 1e-9

    # ground truth (simulated sessions) --------------------------------------
    @property
    def is_simulated(self) -> bool:
        return (self.root / "ground_truth" / "world.json").is_file()

    def ground_truth(self) -> dict | None:
        p = self.root / "ground_truth" / "world.json"
        return json.loads(p.read_text()) if p.is_file() else None

    def ground_truth_trajectory(self):
        """(timestamps_s, camera_to_world (N, 4, 4)) or None."""
        from oaworkstation.sim.trajectory import read_camera_csv

        p = self.root / "ground_truth" / "trajectory.csv"
        return read_camera_csv(p) if p.is_file() else None

    # sensor streams (implemented by each sensor package) --------------------
    def stereo(self):
        """The stereo frames: an ``oaworkstation.recording.stereo_session.StereoSessionReader``."""
        from oaworkstation.recording.stereo_session import StereoSessionReader

        return StereoSessionReader(self.root)

    def sonar_pings(self) -> Iterator:
        """Every received sonar ping, in order (``oaworkstation.sensors.oculus.log.read_pings``)."""
        from oaworkstation.sensors.oculus.log import read_pings

        return read_pings(self.file("sonar", "log"))

    def telemetry(self) -> Iterator:
        """Vehicle states replayed from the tlog (``oaworkstation.sensors.mavlink.tlog.replay_states``)."""
        from oaworkstation.sensors.mavlink.tlog import replay_states

        return replay_states(self.file("telemetry", "tlog"))

    @property
    def marks_path(self) -> Path:
        return self.root / "marks.json"


def wait_for(predicate, timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until true or timeout (a small helper for tests and CLIs)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())
