"""Live session recorder (Qt-free): every frame of every device into one session folder.

Sinks are called from the device threads: stereo frames go to the bounded
JPEG+EXIF writer pool (which counts what it must drop), sonar messages are
appended verbatim to the .oculus log; the vehicle link itself appends its raw
MAVLink packets to the tlog writer (VehicleAdapter.set_tlog). ``stop``
closes every writer, registers each sensor in the manifest, saves the marks
and finishes the session, so a recording read back is a normal Session.
"""

from __future__ import annotations

import shutil
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from oaworkstation.live.models import RecordingStatus

if TYPE_CHECKING:
    from oaworkstation.recording.session import SessionWriter
    from oaworkstation.recording.stereo_session import StereoSessionWriter
    from oaworkstation.sensors.mavlink.tlog import TlogWriter
    from oaworkstation.sensors.oculus.log import OculusLogWriter


def new_session_dir(base: str | Path) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    root = Path(base) / f"session-{stamp}"
    n = 1
    while root.exists():
        n += 1
        root = Path(base) / f"session-{stamp}-{n}"
    return root


class Recorder:
    """Start/stop a recording; ``sink_*`` methods are safe to call from any thread."""

    def __init__(self, settings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self.active = False
        self.root: Path | None = None
        self.session: SessionWriter | None = None  # the writers exist while recording
        self.stereo: StereoSessionWriter | None = None
        self.sonar_log: OculusLogWriter | None = None
        self.tlog: TlogWriter | None = None
        self.t0 = 0.0
        self.counts = {"stereo": 0, "sonar": 0, "telemetry": 0}
        self.drops = {"stereo": 0, "sonar": 0, "telemetry": 0}
        self.errors: list[str] = []
        self._bytes = 0
        self._rate_t = 0.0
        self._rate_bytes = 0
        self._rate = 0.0
        self.camera_info: dict = {}
        self.calibration = None  # StereoCalibration saved with the session

    # lifecycle --------------------------------------------------------------
    def start(self, root: str | Path | None = None, *, stereo: bool = True, sonar: bool = True,
              telemetry: bool = True) -> Path:
        from oaworkstation.recording.session import SessionWriter

        if self.active:
            raise RuntimeError(f"already recording into {self.root}")
        root = Path(root) if root is not None else new_session_dir(self.settings["recording.directory"])
        session = SessionWriter(root, source="live")
        s = self.settings
        with self._lock:
            self.root, self.session = root, session
            self.counts = {k: 0 for k in self.counts}
            self.drops = {k: 0 for k in self.drops}
            self.errors = []
            self._bytes = 0
            if stereo:
                from oaworkstation.recording.stereo_session import StereoSessionWriter

                # every recording.* setting (quality, threads, queue, drop policy, fsync) applies
                self.stereo = StereoSessionWriter.from_settings(root, s, camera=self.camera_info)
            if sonar:
                from oaworkstation.sensors.oculus.log import OculusLogWriter
                from oaworkstation.timebase import Stamp

                start = Stamp(session.epoch.monotonic_ns, session.epoch.wall_ns)
                self.sonar_log = OculusLogWriter(session.path("sonar", "sonar.oculus"), start=start)
            if telemetry:
                from oaworkstation.sensors.mavlink.tlog import TlogWriter

                self.tlog = TlogWriter(session.path("telemetry", "telemetry.tlog"))
            self.t0 = time.monotonic()
            self._rate_t, self._rate_bytes = self.t0, 0
            self.active = True
        return root

    def stop(self, marks: Any = None, **manifest_fields: Any) -> Path | None:
        """Close every writer and finish the manifest; returns the session folder.

        The manifest gets ``duration_s`` (seconds from start to stop, as recorded) and any
        ``manifest_fields`` (e.g. `oaw record`'s ``recording`` block: what ended it).
        """
        with self._lock:
            if not self.active:
                return None
            self.active = False
            duration_s = time.monotonic() - self.t0
            stereo, sonar_log, tlog, session = self.stereo, self.sonar_log, self.tlog, self.session
            self.stereo = self.sonar_log = self.tlog = None
        assert session is not None  # start() made it before going active
        if stereo is not None:
            stats = stereo.close(timeout=30.0)
            self.drops["stereo"] = int(stats.get("dropped", len(stats.get("dropped_indices", []))))
            if self.calibration is not None:
                try:
                    self.calibration.save(session.root / "stereo" / "calibration.json")
                except Exception as exc:
                    self.errors.append(f"stereo calibration not saved: {exc}")
            session.add_sensor("stereo", "stereo", stereo.files(), frames=stats.get("written", 0),
                               dropped=self.drops["stereo"])
        if sonar_log is not None:
            sonar_log.close()
            session.add_sensor("sonar", "sonar", {"log": "sonar/sonar.oculus"}, pings=sonar_log.records)
        if tlog is not None:
            tlog.close()
            session.add_sensor("telemetry", "telemetry", {"tlog": "telemetry/telemetry.tlog"},
                               packets=tlog.records)
        if marks is not None and len(getattr(marks, "marks", [])):
            marks.save(session.root / "marks.json")
        if self.errors:
            session.update(recording_errors=self.errors[-50:])
        session.update(duration_s=round(duration_s, 3), **manifest_fields)
        session.finish()
        return session.root

    # sinks (device threads) --------------------------------------------------
    def sink_stereo(self, frame: Any) -> None:
        writer = self.stereo
        if not self.active or writer is None:
            return
        if writer.write(frame):
            self.counts["stereo"] += 1
            self._bytes += frame.left.nbytes // 8  # JPEG estimate until the pool reports
        else:
            self.drops["stereo"] += 1

    def sink_sonar(self, received: Any) -> None:
        with self._lock:
            if not self.active or self.sonar_log is None:
                return
            try:
                self.sonar_log.write_message(received.raw, received.stamp)
            except Exception as exc:
                self.drops["sonar"] += 1
                self.errors.append(f"sonar: {exc}")
                return
            self.counts["sonar"] += 1
            self._bytes += len(received.raw)

    # status -------------------------------------------------------------------
    def status(self) -> RecordingStatus:
        now = time.monotonic()
        base = Path(self.root) if self.root is not None else Path(self.settings["recording.directory"])
        probe = base if base.exists() else base.parent if base.parent.exists() else Path(".")
        try:
            free_mb = shutil.disk_usage(probe).free / 1e6
        except OSError:
            free_mb = float("nan")
        if self.active:
            if self.tlog is not None:
                self.counts["telemetry"] = self.tlog.records
            if self.sonar_log is not None:
                self._bytes = max(self._bytes, 0)
            if self.stereo is not None:
                st = self.stereo.stats()
                self.drops["stereo"] = max(self.drops["stereo"], int(st.get("dropped", 0) or 0))
            dt = now - self._rate_t
            if dt >= 1.0:
                self._rate = (self._bytes - self._rate_bytes) / dt / 1e6
                self._rate_t, self._rate_bytes = now, self._bytes
        low = free_mb == free_mb and free_mb < self.settings["recording.low_disk_mb"]
        return RecordingStatus(recording=self.active, root=str(self.root or ""),
                               elapsed_s=(now - self.t0) if self.active else 0.0,
                               frames=dict(self.counts), drops=dict(self.drops), bytes_written=self._bytes,
                               disk_rate_mb_s=self._rate if self.active else 0.0, free_mb=free_mb, low_disk=low,
                               message="; ".join(self.errors[-2:]))
