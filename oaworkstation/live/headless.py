"""Headless recording (`oaw record`): the live devices into one session folder, without Qt.

The same pieces the GUI drives, in plain threads: one start-up thread per device
adapter (live/devices.py; the GUI uses one QThread per adapter), the adapters' own
capture threads handing every item to the GUI's :class:`Recorder` sinks, and the
vehicle link appending its raw packets to the recorder's tlog. The main thread
only waits: for every device's first data (then the recording starts, so all
streams begin together), for the duration, a signal or a full disk; and prints
one progress line a second.

The session is written into a staging folder beside ``out`` and renamed onto
``out`` when it is complete, so ``out`` never holds half a session. SIGINT and
SIGTERM end it like the duration does: writers drained, the manifest finished,
saying what ended it and how long it really ran.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

from oaworkstation.live.devices import DeviceAdapter, SimulatedPool, VehicleAdapter, build_devices
from oaworkstation.live.recorder import Recorder
from oaworkstation.stopflag import StopFlag

# session stream -> the device that feeds it
STREAM_DEVICES: dict[str, str] = {"stereo": "stereo", "sonar": "sonar", "telemetry": "vehicle"}
STREAMS: tuple[str, ...] = tuple(STREAM_DEVICES)


class RecordError(RuntimeError):
    """The recording could not be made (a device never delivered, the disk refused); nothing is left."""


class RecordingInterrupted(Exception):
    """A stop request (a signal) came before the devices were live: nothing was recorded or left."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"stopped by {reason} before the devices were live; nothing recorded")
        self.reason = reason


# ---------------------------------------------------------------------------- progress
@dataclass
class Progress:
    """One progress report: what the session holds so far."""

    elapsed_s: float
    duration_s: float | None
    frames: int
    pings: int
    states: int
    bytes_written: int
    free_bytes: float
    dropped: dict[str, int] = field(default_factory=dict)
    low_disk: bool = False  # below recording.low_disk_mb (the GUI's warning level)
    problems: list[str] = field(default_factory=list)  # e.g. "stereo lost"

    def line(self) -> str:
        total = f" / {self.duration_s:g} s" if self.duration_s is not None else " s"
        free = f"{self.free_bytes / 1e6:.0f} MB free" if math.isfinite(self.free_bytes) else "free space unknown"
        text = (f"recording {self.elapsed_s:5.1f}{total}: {self.frames} frames, {self.pings} pings, "
                f"{self.states} states, {self.bytes_written / 1e6:.1f} MB written, {free}")
        drops = ", ".join(f"{n} {k}" for k, n in self.dropped.items() if n)
        notes = ([f"dropped: {drops}"] if drops else []) + self.problems + (["LOW DISK"] if self.low_disk else [])
        return text + (f" ({'; '.join(notes)})" if notes else "")


class SessionBytes:
    """Bytes of the session's files, counted incrementally (cost per call ~ new frames only).

    Stereo pairs are counted from the rows the writer appends to stereo/index.csv
    (a row is written once both JPEGs exist); the sonar log, the tlog and the
    manifest are single files whose size is a stat away.
    """

    SINGLE_FILES = ("session.json", "sonar/sonar.oculus", "telemetry/telemetry.tlog")

    def __init__(self, root: Path) -> None:
        self.root = root
        self._index_offset = 0
        self._partial = b""
        self._stereo_bytes = 0

    def _stereo(self) -> int:
        index = self.root / "stereo" / "index.csv"
        try:
            with open(index, "rb") as fh:
                fh.seek(self._index_offset)
                chunk = fh.read()
        except OSError:
            return self._stereo_bytes
        self._index_offset += len(chunk)
        lines = (self._partial + chunk).split(b"\n")
        self._partial = lines.pop()  # a row still being written
        for row in lines:
            cols = row.decode("utf-8", "replace").split(",")
            if len(cols) < 5 or not cols[0].isdigit():
                continue  # the header
            for rel in cols[3:5]:
                try:
                    self._stereo_bytes += (index.parent / rel).stat().st_size
                except OSError:
                    pass
        return self._stereo_bytes

    def total(self) -> int:
        n = self._stereo()
        for rel in self.SINGLE_FILES:
            try:
                n += (self.root / rel).stat().st_size
            except OSError:
                pass
        return n


def free_bytes(path: Path) -> float:
    try:
        return float(shutil.disk_usage(path).free)
    except OSError:
        return float("nan")


# ---------------------------------------------------------------------------- devices
def device_factories(settings: Any, streams: tuple[str, ...]) -> tuple[SimulatedPool | None, dict]:
    """The adapters the GUI would drive for these settings (live/devices.build_devices, the same
    function the GUI calls), for the wanted streams only.

    The simulated twins run on free loopback ports (nothing outside connects to a
    headless recorder's twins, and a GUI on the same machine keeps the standard ones)
    and the sonar and camera twins run as their own processes, as in the GUI.
    """
    wanted = {STREAM_DEVICES[s] for s in streams}
    return build_devices(settings, free_ports=True, sonar="sonar" in wanted, stereo="stereo" in wanted,
                         vehicle="vehicle" in wanted, processes=True)


class DeviceRunner:
    """One device in a thread of its own, as the GUI's DeviceWorker owns one in a QThread.

    The thread creates and starts the adapter (a slow connect blocks nothing else),
    then stays until :meth:`stop` and stops the adapter itself. It must outlive the
    device: the simulated twins' child processes get SIGTERM when the *thread* that
    spawned them ends (PR_SET_PDEATHSIG follows the creating thread, not the process).
    Every data item is counted and, while ``forwarding``, passed to ``sink``.
    """

    def __init__(self, name: str, factory: Callable[[], DeviceAdapter], sink: Callable[[Any], None] | None) -> None:
        self.name = name
        self.factory = factory
        self.sink = sink
        self.adapter: DeviceAdapter | None = None
        self.error: str | None = None
        self.received = 0
        self.forwarded = 0
        self.sink_errors = 0
        self.forwarding = False  # set while the recorder takes data
        self.first_data = threading.Event()
        self.started = threading.Event()  # start() returned or failed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._life, name=f"record-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _life(self) -> None:
        try:
            adapter = self.factory()
            self.adapter = adapter
            adapter.start(self._on_data)
        except Exception as exc:
            self.error = str(exc) or type(exc).__name__
        finally:
            self.started.set()
        self._stop.wait()
        running, self.adapter = self.adapter, None
        if running is not None:
            try:
                running.stop()
            except Exception as exc:
                self.error = self.error or f"stop failed: {exc}"

    def _on_data(self, item: Any) -> None:
        """Called in the device's own thread for every item."""
        self.received += 1
        self.first_data.set()
        if not self.forwarding:
            return
        self.forwarded += 1
        if self.sink is not None:
            try:
                self.sink(item)
            except Exception:  # a failing sink must not stop the device's thread
                self.sink_errors += 1

    def problem(self) -> str | None:
        """What is wrong with the running device, from its health ("lost", "error"), else None."""
        adapter = self.adapter
        if adapter is None:
            return None
        try:
            state = adapter.health().get("state")
        except Exception as exc:
            return f"{self.name}: {exc}"
        return f"{self.name} {state}" if state in ("lost", "error", "reconnecting", "connecting", "discovering") else None

    def request_stop(self) -> None:
        self.forwarding = False
        self._stop.set()

    def stop(self, timeout_s: float = 15.0) -> None:
        """Ask the device's thread to stop the adapter, and wait for it."""
        self.request_stop()
        if self._thread.ident is not None:
            self._thread.join(timeout_s)


def stereo_calibration(settings: Any, pool: SimulatedPool | None, camera: DeviceRunner | None) -> Any:
    """The stereo calibration saved with the session, chosen as the GUI chooses it:
    the configured file, else the simulated rig's true one, else the camera's own."""
    from oaworkstation.sensors.zed.calibration import calibration_from_rig, load_calibration

    path = settings["camera.calibration_file"]
    if path:
        return load_calibration(path, settings["camera.resolution"])
    if pool is not None:
        return calibration_from_rig(pool.make_scenario().rig, settings["camera.resolution"])
    device = getattr(camera.adapter, "camera", None) if camera is not None else None
    return device.calibration() if device is not None and hasattr(device, "calibration") else None


# ---------------------------------------------------------------------------- the recording
@dataclass
class RecordSummary:
    """What `oaw record` reports at the end (also on stdout as JSON)."""

    session: str
    ended_by: str
    duration_s: float
    frames: int
    pings: int
    states: int
    telemetry_packets: int
    bytes_written: int
    dropped: dict[str, int]
    errors: list[str]

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class HeadlessRecording:
    """Start the devices, record until the duration or :meth:`request_stop`, finish the session.

    ``run()`` is the whole life; ``request_stop(reason)`` may be called from any
    thread or from a signal handler (it only sets an event).
    """

    def __init__(self, settings: Any, root: Path, *, duration_s: float | None, streams: tuple[str, ...] = STREAMS,
                 progress: TextIO | None = None, interval_s: float = 1.0, startup_timeout_s: float = 60.0,
                 min_free_mb: float = 100.0, manifest: dict | None = None) -> None:
        self.settings = settings
        self.root = Path(root)
        self.duration_s = duration_s
        self.streams = tuple(streams)
        self.progress = progress
        self.interval_s = interval_s
        self.startup_timeout_s = startup_timeout_s
        self.min_free_bytes = min_free_mb * 1e6
        self.manifest = dict(manifest or {})
        self.recorder = Recorder(settings)
        self.pool: SimulatedPool | None = None
        self.devices: dict[str, DeviceRunner] = {}
        self._stop = StopFlag()  # a signal handler sets it too (see SignalStop)
        self.stop_reason: str | None = None
        self.started_at: float | None = None  # monotonic time the recorder started

    def request_stop(self, reason: str, *, from_signal: bool = False) -> None:
        """End the recording; ``from_signal`` inside a signal handler (takes no lock)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        if from_signal:
            self._stop.set_from_signal()
        else:
            self._stop.set()

    def _say(self, text: str) -> None:
        if self.progress is not None:
            print(text, file=self.progress, flush=True)

    # ------------------------------------------------------------------ start-up
    def _start_devices(self) -> None:
        self.pool, factories = device_factories(self.settings, self.streams)
        sinks = {"stereo": self.recorder.sink_stereo, "sonar": self.recorder.sink_sonar, "vehicle": None}
        # the camera takes longest to open: start it first, as the GUI does
        for name in sorted(factories, key=lambda n: (n != "stereo", n)):
            runner = DeviceRunner(name, factories[name], sinks[name])
            self.devices[name] = runner
            runner.start()

    def _wait_until_live(self) -> None:
        """Until every device has delivered data; raises RecordError naming the ones that did not."""
        end = time.monotonic() + self.startup_timeout_s
        last_line = 0.0
        while not self._stop.is_set():
            failed = {n: d.error for n, d in self.devices.items() if d.error}
            if failed:
                raise RecordError("; ".join(f"{n} did not start: {e}" for n, e in failed.items()))
            waiting = [n for n, d in self.devices.items() if not d.first_data.is_set()]
            if not waiting:
                return
            now = time.monotonic()
            if now > end:
                raise RecordError(f"no data within {self.startup_timeout_s:g} s from: {', '.join(waiting)} "
                                  f"(check the device settings; --sensors records a subset)")
            if now - last_line >= self.interval_s:
                last_line = now
                states = ", ".join(f"{n} {'live' if d.first_data.is_set() else 'starting'}"
                                   for n, d in self.devices.items())
                self._say(f"waiting for the devices: {states}")
            self._stop.wait(0.05)

    def _start_recorder(self) -> None:
        camera = self.devices.get("stereo")
        if camera is not None and camera.adapter is not None and hasattr(camera.adapter, "info"):
            try:
                self.recorder.camera_info = camera.adapter.info()
            except Exception:
                self.recorder.camera_info = {}
        self.recorder.start(self.root, stereo="stereo" in self.streams, sonar="sonar" in self.streams,
                            telemetry="telemetry" in self.streams)
        self.started_at = time.monotonic()
        vehicle = self.devices.get("vehicle")
        if vehicle is not None and isinstance(vehicle.adapter, VehicleAdapter) and self.recorder.tlog is not None:
            if not vehicle.adapter.set_tlog(self.recorder.tlog):
                self.recorder.errors.append("telemetry: the vehicle link cannot record raw packets")
        for d in self.devices.values():
            d.forwarding = True
        if "stereo" in self.streams:  # saved with the session when it stops
            try:
                self.recorder.calibration = stereo_calibration(self.settings, self.pool, camera)
            except Exception as exc:
                self.recorder.errors.append(f"stereo calibration not saved: {exc}")

    # ------------------------------------------------------------------ running
    def _progress(self, counter: SessionBytes) -> Progress:
        elapsed = time.monotonic() - self.started_at if self.started_at is not None else 0.0
        status = self.recorder.status()
        vehicle = self.devices.get("vehicle")
        problems = [p for p in (d.problem() for d in self.devices.values()) if p]
        return Progress(elapsed, self.duration_s, status.frames.get("stereo", 0), status.frames.get("sonar", 0),
                        vehicle.forwarded if vehicle is not None else 0, counter.total(), free_bytes(self.root),
                        {k: v for k, v in status.drops.items() if v}, status.low_disk, problems)

    def _record(self) -> None:
        """Wait for the duration, a stop request or a full disk; a progress line every interval."""
        assert self.started_at is not None
        counter = SessionBytes(self.root)
        deadline = self.started_at + self.duration_s if self.duration_s is not None else math.inf
        next_line = self.started_at + self.interval_s
        while True:
            if self._stop.wait(max(0.0, min(next_line, deadline) - time.monotonic())):
                return
            now = time.monotonic()
            if now >= deadline:
                self.request_stop("duration")
                return
            if now >= next_line:
                p = self._progress(counter)
                self._say(p.line())
                while next_line <= now:  # a stalled second is skipped, not reported twice
                    next_line += self.interval_s
                if p.free_bytes < self.min_free_bytes:
                    self._say(f"free disk space below {self.min_free_bytes / 1e6:g} MB: ending the session")
                    self.request_stop("low disk space")

    def _finish(self) -> Path:
        """Stop taking data, close every writer, finish the manifest."""
        for d in self.devices.values():
            d.forwarding = False
        vehicle = self.devices.get("vehicle")
        if vehicle is not None and isinstance(vehicle.adapter, VehicleAdapter):
            vehicle.adapter.set_tlog(None)
        assert self.started_at is not None
        info = dict(self.manifest, ended_by=self.stop_reason or "unknown",
                    requested_duration_s=self.duration_s, sensors=list(self.streams),
                    simulated=bool(self.settings["sim.enabled"]))
        root = self.recorder.stop(recording=info)
        assert root is not None
        return root

    def _stop_devices(self) -> None:
        for d in self.devices.values():  # all at once: each stop may take seconds
            d.request_stop()
        if self.started_at is None and self.pool is not None:
            self.pool.stop()  # stopped during start-up: end the twins now, so no device waits for one
        for d in self.devices.values():
            d.stop()
        if self.pool is not None:
            self.pool.stop()

    def run(self) -> RecordSummary | None:
        """The whole recording; None when stopped before the devices were live (nothing written)."""
        try:
            self._start_devices()
            self._wait_until_live()
            if self._stop.is_set():
                return None
            self._start_recorder()
            self._record()
            root = self._finish()
        except BaseException as exc:
            if self.recorder.active:  # close what was written: a readable session, saying why it ended
                try:
                    self.recorder.stop(recording=dict(self.manifest, ended_by=f"error: {exc}"))
                except Exception:
                    pass
            raise
        finally:
            self._stop_devices()
        return self._summary(root)

    def _summary(self, root: Path) -> RecordSummary:
        from oaworkstation.recording.session import Session

        manifest = Session(root).manifest
        sensors = manifest.get("sensors", {})
        vehicle = self.devices.get("vehicle")
        return RecordSummary(
            session=str(root), ended_by=self.stop_reason or "unknown",
            duration_s=float(manifest.get("duration_s", 0.0)),
            frames=int(sensors.get("stereo", {}).get("frames", 0)),
            pings=int(sensors.get("sonar", {}).get("pings", 0)),
            states=vehicle.forwarded if vehicle is not None else 0,
            telemetry_packets=int(sensors.get("telemetry", {}).get("packets", 0)),
            bytes_written=SessionBytes(root).total(),
            dropped={k: v for k, v in self.recorder.drops.items() if v},
            errors=list(self.recorder.errors))


# ---------------------------------------------------------------------------- staging and signals
def staging_dir(out: Path) -> Path:
    """Where the session is written until complete: beside ``out`` (same disk, so the final
    rename is atomic), or ``out`` itself when it is a mount point (an empty disk given whole)."""
    if out.is_dir() and os.path.ismount(out):
        return out
    return out.parent / f".{out.name}.recording-{os.getpid()}"


class SignalStop:
    """While active, SIGINT and SIGTERM ask ``recording`` to stop instead of killing the process.

    A second signal while the session is being finished is only acknowledged: the
    writers are draining and cutting them would leave half a session.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, recording: HeadlessRecording) -> None:
        self.recording = recording
        self.received: list[str] = []
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        self.received.append(name)
        if len(self.received) == 1:
            self.recording.request_stop(name, from_signal=True)
        else:
            try:
                self.recording._say(f"{name}: already finishing the session")
            except RuntimeError:  # the main thread was printing: a reentrant write is refused
                pass

    def __enter__(self) -> "SignalStop":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()


def record_session(settings: Any, out: str | Path, *, duration_s: float | None, streams: tuple[str, ...] = STREAMS,
                   progress: TextIO | None = sys.stderr, startup_timeout_s: float = 60.0,
                   min_free_mb: float = 100.0, manifest: dict | None = None,
                   on_recording: Callable[[HeadlessRecording], None] | None = None) -> RecordSummary:
    """Record one session into ``out`` (absent or an empty folder); see the module docstring.

    Raises RecordingInterrupted when a signal came before the devices were live
    and RecordError when a device never delivers or the folder cannot be written;
    nothing is left behind in either case.
    """
    out = Path(out)
    stage = staging_dir(out)
    created: list[Path] = []  # folders made here, removed again when nothing is recorded
    try:
        for parent in reversed([out.parent, *out.parent.parents]):
            if not parent.exists():
                parent.mkdir()
                created.append(parent)
        if stage != out:
            stage.mkdir()
            created.append(stage)
    except OSError as exc:
        _remove(created, stage)
        raise RecordError(f"{exc.filename or out}: cannot create the session folder ({exc.strerror})") from None
    recording = HeadlessRecording(settings, stage, duration_s=duration_s, streams=streams, progress=progress,
                                  startup_timeout_s=startup_timeout_s, min_free_mb=min_free_mb, manifest=manifest)
    if on_recording is not None:
        on_recording(recording)
    try:
        with SignalStop(recording):
            summary = recording.run()
    except BaseException:
        if recording.started_at is None:
            _remove(created, stage)  # nothing was recorded
        else:
            recording._say(f"the session recorded so far is in {stage}")
        raise
    if summary is None:
        _remove(created, stage)
        raise RecordingInterrupted(recording.stop_reason or "a stop request")
    if stage != out:
        try:
            stage.replace(out)  # onto an absent or empty folder: atomic
        except OSError as exc:
            raise RecordError(f"{out}: the session is complete in {stage} but could not be moved to {out} "
                              f"({exc.strerror})") from None
        summary.session = str(out)
    return summary


def _remove(created: list[Path], stage: Path) -> None:
    if stage in created:
        shutil.rmtree(stage, ignore_errors=True)
    for d in reversed([c for c in created if c != stage]):
        try:
            d.rmdir()
        except OSError:
            pass
