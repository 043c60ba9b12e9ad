"""Qt-free adapters from the live device classes to what the GUI's workers need.

Each adapter wraps one live device of the other packages (sonar client, stereo
camera + capture thread, vehicle link) behind the same small surface: start
with a data callback, stop, health, read back settings as 'section.name' keys,
apply one setting and report the device's confirmation or error. The GUI's
QThread workers own an adapter each; nothing here imports Qt.

``SimulatedPool`` starts the simulated twins (sonar server on loopback TCP,
ArduSub over loopback UDP) for the default start-up and the tests.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from oaworkstation.live.allocator import keep_freed_memory
from oaworkstation.live.cameras import open_camera
from oaworkstation.live.child_process import end_child_process
from oaworkstation.live.thread_priority import nice_below_parent
from oaworkstation.sensors.mavlink.link import VehicleLink
from oaworkstation.sensors.mavlink.sim_vehicle import SimulatedArduSub
from oaworkstation.sensors.oculus.client import SonarClient
from oaworkstation.sensors.oculus.simserver import SimulatedSonar
from oaworkstation.sensors.zed.capture import CaptureThread

if TYPE_CHECKING:
    import subprocess

    from oaworkstation.live.child_process import PipeConnection
    from oaworkstation.sensors.oculus.types import ReceivedPing
    from oaworkstation.sensors.zed.camera import StereoCamera


class DeviceUnavailable(RuntimeError):
    """A device (or the package that drives it) is not available: the message says why."""


# the simulated sensors' processes: below the UI thread, level with the workstation's own worker
# threads (live/thread_priority.py) and above the background children (BACKGROUND_NICENESS), as
# the real sensors, on their own hardware, are never slowed by the laptop's background work
SIMULATOR_NICENESS = 4
# The camera twin, once it has built its textures and sends frames, goes below the sonar twin,
# level with the background children (live/sim_camera_proc.py): a VGA pair takes 44 ms of CPU,
# so 15 fps needs two thirds of a core on its own, and on two cores something has to give. It is
# the camera twin (fewer frames; SLAM tracks at the rate it gets): the sonar's every ping feeds
# the obstacle warning and the sonar pane, and a real ZED renders nothing on the laptop
# (bench_gui --replay shows the stereo pane at the camera's rate). Its start stays at
# SIMULATOR_NICENESS, so that the first frame is as prompt as before.
CAMERA_SIMULATOR_NICENESS = 8


def _die_with_parent() -> None:
    """preexec_fn of the simulator processes: SIGTERM when the workstation dies (Linux prctl),
    so a killed workstation never leaves a simulated sonar holding its port; and a lower
    scheduling priority (``SIMULATOR_NICENESS``): on the dive the sensors render on their own
    hardware, so on the simulated pool their rendering must not take the cores the UI thread
    and the processing need (on two cores the pool's twins alone use about one).

    PR_SET_PDEATHSIG fires when the *thread* that started the child ends, not the process:
    start a child from a thread that lives as long as the child (the GUI's device QThreads,
    oaw record's DeviceRunner threads), never from a short-lived one."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except Exception:
        pass
    nice_below_parent(SIMULATOR_NICENESS)


def _udp_port(connection: str, default: int = 14550) -> int:
    """The port of a pymavlink 'udpin:HOST:PORT' / 'udpout:HOST:PORT' string (the simulated
    vehicle sends to where the ground station listens)."""
    try:
        return int(connection.rsplit(":", 1)[1])
    except (IndexError, ValueError):
        return default


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A currently free loopback port (for UDP twins that cannot bind port 0 themselves)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ApplyResult = tuple[bool, str, Any]  # ok, message, confirmed value


class DeviceAdapter:
    """One device as the GUI sees it. Subclasses wrap a live device class."""

    name = "device"
    section = ""

    def start(self, on_data: Callable[[Any], None]) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def health(self) -> dict:
        return {}

    def read_back(self) -> dict[str, Any]:
        return {}

    def apply(self, key: str, value: Any) -> ApplyResult:
        return False, f"{key}: {self.name} has no settable parameters", None


# ---------------------------------------------------------------------------
def _sonar_section_keys() -> tuple[str, ...]:
    from oaworkstation.settings.schema import schema

    return tuple(p.name for p in schema()["sonar"].params)


# What a ping tells about the fire settings it answered: key -> (ping attribute, tolerance)
PING_CONFIRMS = {"range_m": ("range_m", 0.02), "gain_percent": ("gain_percent", 0.6),
                 "data_bits": ("data_bits", 0), "beams": ("n_beams", 0), "mode": ("master_mode", 0)}


class SonarAdapter(DeviceAdapter):
    """The Oculus TCP link (sensors.oculus.client.SonarClient).

    A changed fire setting counts as confirmed when a ping fired with it
    arrives (range, gain, bit depth, beams and mode are in every ping header);
    the other settings are confirmed by the client's accepted fire message.
    """

    name = "sonar"
    section = "sonar"

    def __init__(self, settings, host: str | None = None, port: int | None = None,
                 status_port: int | None = None, confirm_timeout_s: float = 4.0) -> None:
        self.settings = settings
        self.host = host if host is not None else (settings["sonar.host"] or None)
        self.port = int(port if port is not None else settings["sonar.port"])
        self.status_port = int(status_port if status_port is not None else settings["sonar.status_port"])
        self.confirm_timeout_s = confirm_timeout_s
        self.client: SonarClient | None = None  # made by start()
        self._latest: ReceivedPing | None = None
        self._cond = threading.Condition()

    def fire_settings(self) -> dict:
        out = {k: self.settings[f"sonar.{k}"] for k in _sonar_section_keys()}
        out.update(host=self.host or "", port=self.port, status_port=self.status_port)
        return out

    def _on_ping(self, received: Any) -> None:
        with self._cond:
            self._latest = received
            self._cond.notify_all()

    def start(self, on_data: Callable[[Any], None]) -> None:
        self.client = SonarClient(host=self.host, port=self.port, status_port=self.status_port,
                                  settings=self.fire_settings())
        self.client.add_ping_callback(self._on_ping)
        self.client.add_ping_callback(on_data)
        self.client.start()

    def stop(self) -> None:
        if self.client is not None:
            self.client.stop()
            self.client = None

    def health(self) -> dict:
        return dict(self.client.health()) if self.client is not None else {}

    def read_back(self) -> dict[str, Any]:
        if self.client is None:
            return {}
        return {f"sonar.{k}": v for k, v in self.client.current_settings().items()}

    @staticmethod
    def _ping_value(ping: Any, name: str) -> Any:
        attr = PING_CONFIRMS[name][0]
        v = getattr(ping, attr, None)
        if name == "mode" and v is not None:
            return {1: "LF", 2: "HF"}.get(int(v), v)
        return v

    def wait_for_ping_with(self, name: str, value: Any, timeout_s: float) -> Any:
        """Block until a ping shows ``name == value``; returns the ping's value or raises."""
        tol = PING_CONFIRMS[name][1]
        end = time.monotonic() + timeout_s
        seen = None
        with self._cond:
            while True:
                if self._latest is not None:
                    seen = self._ping_value(self._latest.ping, name)
                    ok = (seen == value) if tol == 0 or isinstance(value, str) else \
                        (seen is not None and abs(float(seen) - float(value)) <= tol * max(1.0, abs(float(value))))
                    if ok:
                        return seen
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no ping with {name} = {value} within {timeout_s:g} s (last ping: {seen})")
                self._cond.wait(left)

    def apply(self, key: str, value: Any) -> ApplyResult:
        section, _, name = key.partition(".")
        if section != "sonar" or name not in _sonar_section_keys():
            return False, f"{key}: not a sonar setting", None
        if self.client is None:
            return False, f"{key}: the sonar is not connected", None
        try:
            with self._cond:
                self._latest = None  # confirmation must come from a ping fired after the change
            applied = self.client.apply_settings(**{name: value})
        except Exception as exc:  # the client's validation or link error, shown to the user
            return False, f"{key}: sonar rejected {value!r}: {exc}", None
        confirmed = applied.get(name, value)
        if name in PING_CONFIRMS:
            try:
                seen = self.wait_for_ping_with(name, confirmed, self.confirm_timeout_s)
            except TimeoutError as exc:
                return False, f"{key}: sent, but {exc}", None
            return True, f"sonar confirmed {name} = {seen} (ping header)", confirmed
        return True, f"sonar accepted {name} = {confirmed}", confirmed


# ---------------------------------------------------------------------------
CAMERA_KEYS = ("resolution", "fps", "exposure_percent", "gain_percent")


class _CameraSettings(DeviceAdapter):
    """Read-back and apply of the live camera settings, shared by both camera adapters."""

    reopen_keys: tuple[str, ...] = ("resolution",)
    options: dict[str, Any]  # the camera's open options (each subclass sets them)

    def info(self) -> dict:
        """The camera's current settings and counters."""
        raise NotImplementedError

    def _is_open(self) -> bool:
        raise NotImplementedError

    def _reopen(self) -> None:
        raise NotImplementedError

    def _set(self, name: str, value: Any) -> None:
        """Apply one setting; raise with the device's reason when it refuses."""
        raise NotImplementedError

    def read_back(self) -> dict[str, Any]:
        info = self.info()
        return {f"camera.{k}": info[k] for k in CAMERA_KEYS if k in info}

    def apply(self, key: str, value: Any) -> ApplyResult:
        section, _, name = key.partition(".")
        if section != "camera" or name not in CAMERA_KEYS:
            return False, f"{key}: not a live camera setting", None
        if not self._is_open():
            return False, f"{key}: the camera is not open", None
        try:
            if name in self.reopen_keys:
                self.options[name] = value
                self._reopen()
            else:
                self._set(name, value)
        except Exception as exc:
            return False, f"{key}: camera rejected {value!r}: {exc}", None
        confirmed = self.info().get(name, value)
        return True, f"camera confirmed {name} = {confirmed}", confirmed


class CameraAdapter(_CameraSettings):
    """The ZED2 (or simulated / playback) camera with its capture thread."""

    name = "stereo"
    section = "camera"

    def __init__(self, settings, backend: str | None = None, **options: Any) -> None:
        self.settings = settings
        self.backend = backend or settings["camera.backend"]
        self.options = options
        self.camera: StereoCamera | None = None  # open between start() and stop()
        self.capture: CaptureThread | None = None
        self._on_data: Callable | None = None

    def _open(self) -> None:
        opts = dict(self.options)
        opts.setdefault("resolution", self.settings["camera.resolution"])
        opts.setdefault("fps", self.settings["camera.fps"])
        if self.backend == "uvc":
            opts.setdefault("device_index", self.settings["camera.device_index"])
        if self.backend == "playback":
            opts.setdefault("session", self.settings["camera.playback_session"])
        if self.settings["camera.calibration_file"]:
            opts.setdefault("calibration_file", self.settings["camera.calibration_file"])
        self.camera = open_camera(self.backend, **opts)
        self.camera.open()
        self.capture = CaptureThread(self.camera, self._deliver)
        self.capture.start()

    def _deliver(self, frame: Any, *rest: Any) -> None:
        if self._on_data is not None:
            self._on_data(frame)

    def start(self, on_data: Callable[[Any], None]) -> None:
        self._on_data = on_data
        self._open()

    def stop(self) -> None:
        if self.capture is not None:
            self.capture.stop()
            self.capture = None
        if self.camera is not None:
            self.camera.close()
            self.camera = None

    def health(self) -> dict:
        """The capture thread's counters (frames, fps, errors) plus the camera's own drops."""
        if self.capture is None:
            return {}
        out = dict(self.capture.counters())
        try:
            info = self.camera.info() if self.camera is not None else {}
        except Exception:
            info = {}
        out["drops"] = int(info.get("dropped", 0) or 0) + int(info.get("missed_ticks", 0) or 0)
        if out.get("last_error") and not out.get("running", True):
            out["state"] = "error"
        return out

    def info(self) -> dict:
        return dict(self.camera.info()) if self.camera is not None else {}

    reopen_keys = ("resolution", "fps")  # a mode change reopens the camera (the capture thread owns it)

    def _is_open(self) -> bool:
        return self.camera is not None

    def _reopen(self) -> None:
        on_data = self._on_data
        self.stop()
        self._on_data = on_data
        self._open()

    def _set(self, name: str, value: Any) -> None:
        assert self.camera is not None  # apply() checks _is_open() first
        self.camera.set(**{name: value})


# ---------------------------------------------------------------------------
class ProcessCameraAdapter(_CameraSettings):
    """The simulated ZED2 running in its own process (live/sim_camera_proc.py), frames over a pipe.

    Same surface as CameraAdapter; the frames arrive in this adapter's reader
    thread, as they would from a capture thread.
    """

    name = "stereo"
    section = "camera"

    def __init__(self, settings, launched: tuple[list[str], subprocess.Popen[bytes]] | None = None) -> None:
        """``launched``: (command, process) of a camera process started ahead (``launch_camera_process``);
        used by ``start`` if its command is still the one the settings ask for, ended otherwise."""
        self.settings = settings
        self.options = {"resolution": settings["camera.resolution"], "fps": settings["camera.fps"]}
        self._launched = launched
        self.proc: subprocess.Popen[bytes] | None = None  # the camera process, between start() and stop()
        self.conn: PipeConnection | None = None
        self._reader: threading.Thread | None = None
        self._on_data: Callable | None = None
        self._info: dict = {}
        self._reply: tuple | None = None
        self._reply_ready = threading.Event()
        self._lock = threading.Lock()
        self.frames = 0
        self.errors = 0
        self.last_error: str | None = None
        self._arrivals: list[float] = []

    def start(self, on_data: Callable[[Any], None]) -> None:
        from oaworkstation.live.child_process import PipeConnection

        self._on_data = on_data
        cmd = camera_process_command(self.settings, self.options["resolution"], self.options["fps"])
        launched, self._launched = self._launched, None
        if launched is not None and launched[0] == cmd and launched[1].poll() is None:
            self.proc = launched[1]
        else:
            if launched is not None:  # started for other settings (or it died): end it
                _discard_process(launched[1])
            self.proc = launch_camera_process(cmd)
        self.conn = PipeConnection(self.proc.stdout, self.proc.stdin)
        try:
            kind, payload = self.conn.recv()
        except EOFError:
            code = self.proc.wait(5)
            self.stop()
            raise DeviceUnavailable(f"simulated camera process exited (status {code})") from None
        if kind != "ready":
            self.stop()
            raise DeviceUnavailable(f"simulated camera: {payload}")
        self._info = dict(payload)
        self._reader = threading.Thread(target=self._read, name="sim-camera-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            conn = self.conn
            if conn is None:  # stopped
                return
            try:
                kind, *rest = conn.recv()
            except (EOFError, OSError, ValueError):
                return
            except Exception as exc:  # a cut message: the link is gone
                self.last_error = str(exc)
                return
            if kind == "frame":
                now = time.monotonic()
                with self._lock:
                    self.frames += 1
                    self._arrivals.append(now)
                    del self._arrivals[:-64]
                if self._on_data is not None:
                    self._on_data(rest[0])
            elif kind == "grab_error":
                self.errors += 1
                self.last_error = rest[0]
            else:  # a reply to set/info
                self._reply = (kind, *rest)
                self._reply_ready.set()

    def _request(self, msg: tuple, timeout: float = 5.0) -> tuple:
        self._reply_ready.clear()
        assert self.conn is not None  # callers check that the process runs
        self.conn.send(msg)
        if not self._reply_ready.wait(timeout):
            raise TimeoutError("the camera process did not answer")
        assert self._reply is not None  # the reader sets it before the event
        return self._reply

    def stop(self) -> None:
        conn, proc, reader = self.conn, self.proc, self._reader
        self.conn = self.proc = self._reader = None
        end_child_process(conn, proc, reader)
        launched, self._launched = self._launched, None
        if launched is not None:
            _discard_process(launched[1])

    def health(self) -> dict:
        with self._lock:
            arr = list(self._arrivals)
        fps = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) > 1 and arr[-1] > arr[0] else 0.0
        if arr and time.monotonic() - arr[-1] > 2.0:
            fps = 0.0
        alive = self.proc is not None and self.proc.poll() is None
        out = {"frames": self.frames, "fps": round(fps, 3), "errors": self.errors, "last_error": self.last_error,
               "running": alive}
        if not alive and self.proc is not None:
            out["state"] = "lost"
        return out

    def info(self) -> dict:
        if self.conn is None:
            return dict(self._info)
        try:
            kind, payload = self._request(("info", None))
            self._info = dict(payload)
        except (TimeoutError, OSError, ValueError):
            pass
        return dict(self._info)

    reopen_keys = ("resolution",)  # a mode change restarts the camera process

    def _is_open(self) -> bool:
        return self.conn is not None

    def _reopen(self) -> None:
        on_data = self._on_data
        assert on_data is not None  # set by start(), which opened the camera
        self.stop()
        self.start(on_data)

    def _set(self, name: str, value: Any) -> None:
        _, ok, msg, _applied = self._request(("set", {name: value}))
        if not ok:
            raise ValueError(msg)


def camera_process_command(settings, resolution: str, fps: float) -> list[str]:
    """The command line of the simulated camera's process (live/sim_camera_proc.py)."""
    import sys

    return [sys.executable, "-c", "from oaworkstation.live.sim_camera_proc import main; main()",
            settings["sim.preset"], str(settings["sim.seed"]), str(settings["sim.duration_s"]), str(resolution),
            str(fps)]


def _discard_process(proc: subprocess.Popen[bytes]) -> None:
    """End a camera process started ahead that no adapter uses (it may still be building textures)."""
    if proc.poll() is None:
        proc.kill()
    proc.wait(5.0)
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            pipe.close()


def launch_camera_process(cmd: list[str]) -> subprocess.Popen[bytes]:
    """Start the simulated camera's process; it renders its first frame once its textures are built."""
    import subprocess

    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent)


# ---------------------------------------------------------------------------
class VehicleAdapter(DeviceAdapter):
    """The MAVLink vehicle link: telemetry states and the parameter protocol."""

    name = "vehicle"
    section = "ardusub"

    def __init__(self, settings, connection: str | None = None) -> None:
        self.settings = settings
        self.connection = connection or settings["vehicle.connection"]
        self.link: VehicleLink | None = None  # made by start()

    def start(self, on_data: Callable[[Any], None]) -> None:
        self.link = VehicleLink(self.connection)
        self.link.add_state_callback(on_data)
        self.link.start()

    def stop(self) -> None:
        if self.link is not None:
            self.link.stop()
            self.link = None

    def health(self) -> dict:
        return dict(self.link.health()) if self.link is not None else {}

    def set_tlog(self, writer: Any) -> bool:
        """Have the link append every raw packet it receives to ``writer`` (a TlogWriter), or stop."""
        if self.link is None:
            return False
        self.link.set_recorder(writer)
        return True

    def read_back(self, timeout: float = 5.0) -> dict[str, Any]:
        if self.link is None:
            return {}
        params = self.link.request_all_params(timeout)
        return {f"ardusub.{k}": v for k, v in params.items()}

    def apply(self, key: str, value: Any) -> ApplyResult:
        section, _, name = key.partition(".")
        if section != "ardusub":
            return False, f"{key}: not a vehicle parameter", None
        if self.link is None:
            return False, f"{key}: the vehicle link is not up", None
        try:
            confirmed = self.link.set_param(name, value, 3.0)
        except Exception as exc:
            return False, f"{key}: vehicle did not confirm {value!r}: {exc}", None
        if confirmed is None or isinstance(confirmed, bool):
            confirmed = self.link.get_param(name)
        return True, f"vehicle confirmed {name} = {confirmed}", confirmed


# ---------------------------------------------------------------------------
@dataclass
class SimulatedPool:
    """The simulated twins for the default start-up: one scenario shared by all.

    ``free_ports=True`` (tests) binds every server to a free loopback port;
    the user's default is the standard ports (52100/52102, MAVLink 14550).
    """

    settings: Any
    free_ports: bool = False
    processes: bool = False  # run the sonar twin as its own process (`oaw sonar serve --sim`)
    scenario: Any = None
    sonar_process: Any = None
    camera_launched: Any = None  # (command, process) of the camera process prestart_camera started
    process_log: list = field(default_factory=list)
    sonar_server: Any = None
    vehicle_sim: Any = None
    sonar_endpoint: tuple[str, int, int] | None = None
    vehicle_connection: str | None = None
    errors: dict = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def make_scenario(self):
        """The one shared scenario (the workers ask for it from their threads at once)."""
        with self._lock:
            if self.scenario is None:
                from oaworkstation.sim.scenario import PoolScenario

                s = self.settings
                self.scenario = PoolScenario.from_preset(s["sim.preset"], seed=s["sim.seed"],
                                                         duration_s=s["sim.duration_s"])
            return self.scenario

    def _sonar_subprocess(self, port: int, status_port: int) -> int:
        """Start `oaw sonar serve --sim` and return its TCP port (read from its start-up line).

        A separate process, like the real sonar: its rendering does not compete
        with the UI thread for this process's interpreter lock.
        """
        import json
        import subprocess

        proc = self.sonar_process
        if proc is None:
            proc = subprocess.Popen(self._sonar_cmd(port, status_port), stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=_die_with_parent)
            self.sonar_process = proc
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            line = proc.stderr.readline()
            if not line:
                break
            self.process_log.append(line.rstrip())
            if line.startswith("{"):
                try:
                    info = json.loads(line).get("serving")
                except ValueError:
                    continue
                if info:
                    threading.Thread(target=self._drain, args=(proc,), name="sim-sonar-log", daemon=True).start()
                    return int(info.get("port", port))
        self.stop()
        tail = " | ".join(self.process_log[-3:])
        raise DeviceUnavailable(f"simulated sonar process did not start: {tail or 'no output'}")

    def prestart(self) -> None:
        """Launch the sonar process now (it takes seconds to start), before the window is built;
        the sonar worker then only waits for it."""
        if not self.processes or self.sonar_process is not None:
            return
        import subprocess

        s = self.settings
        self._prestart_ports = (0 if self.free_ports else s["sonar.port"],
                                free_port(socket.SOCK_DGRAM) if self.free_ports else s["sonar.status_port"])
        self.sonar_process = subprocess.Popen(self._sonar_cmd(*self._prestart_ports), stdin=subprocess.DEVNULL,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                              preexec_fn=_die_with_parent)

    def _sonar_cmd(self, port: int, status_port: int) -> list[str]:
        import sys

        s = self.settings
        return [sys.executable, "-m", "oaworkstation", "sonar", "serve", "--sim", "--host", "127.0.0.1",
                "--port", str(port), "--status-port", str(status_port), "--preset", s["sim.preset"],
                "--seed", str(s["sim.seed"]), "--duration", repr(float(s["sim.duration_s"]))]

    def _drain(self, proc) -> None:
        for line in proc.stderr:
            self.process_log.append(line.rstrip())
            del self.process_log[:-200]

    def start_sonar(self) -> tuple[str, int, int]:

        if self.sonar_process is not None and getattr(self, "_prestart_ports", None):
            port, status_port = self._prestart_ports
        else:
            port = 0 if self.free_ports else self.settings["sonar.port"]
            status_port = free_port(socket.SOCK_DGRAM) if self.free_ports else self.settings["sonar.status_port"]
        if self.processes:
            real_port = self._sonar_subprocess(port, status_port)
            self.sonar_endpoint = ("127.0.0.1", real_port, int(status_port))
            return self.sonar_endpoint
        self.sonar_server = SimulatedSonar(scenario=self.make_scenario(), host="127.0.0.1", port=port,
                                           status_port=status_port)
        self.sonar_server.start()
        self.sonar_endpoint = ("127.0.0.1", int(self.sonar_server.port), int(status_port))
        return self.sonar_endpoint

    def start_vehicle(self) -> str:
        port = free_port(socket.SOCK_DGRAM) if self.free_ports else _udp_port(self.settings["vehicle.connection"])
        self.vehicle_sim = SimulatedArduSub(scenario=self.make_scenario(), out=f"udpout:127.0.0.1:{port}")
        self.vehicle_sim.start()
        self.vehicle_connection = f"udpin:127.0.0.1:{port}"
        return self.vehicle_connection

    def stop(self) -> None:
        with self._lock:
            launched, self.camera_launched = self.camera_launched, None
        if launched is not None:  # prestarted, never taken over by an adapter
            _discard_process(launched[1])
        proc, self.sonar_process = self.sonar_process, None
        if proc is not None and proc.poll() is None:
            proc.terminate()  # the server stops cleanly on SIGTERM
            try:
                proc.wait(5.0)
            except Exception:
                proc.kill()
                proc.wait(5.0)
        if proc is not None and proc.stderr is not None:
            proc.stderr.close()
        for attr in ("sonar_server", "vehicle_sim"):
            dev = getattr(self, attr)
            if dev is not None:
                try:
                    dev.stop()
                finally:
                    setattr(self, attr, None)

    # adapters wired to the twins ------------------------------------------
    def sonar_adapter(self) -> SonarAdapter:
        host, port, status_port = self.sonar_endpoint or self.start_sonar()
        return SonarAdapter(self.settings, host=host, port=port, status_port=status_port)

    def prestart_camera(self) -> None:
        """Launch the camera's process now, before the window is built (building its textures takes
        seconds on two cores); the first camera adapter takes it over."""
        if self.processes and self.camera_launched is None:
            s = self.settings
            cmd = camera_process_command(s, s["camera.resolution"], s["camera.fps"])
            self.camera_launched = (cmd, launch_camera_process(cmd))

    def camera_adapter(self) -> DeviceAdapter:
        if self.processes:
            with self._lock:
                launched, self.camera_launched = self.camera_launched, None
            return ProcessCameraAdapter(self.settings, launched)
        return CameraAdapter(self.settings, backend="sim", scenario=self.make_scenario())

    def vehicle_adapter(self) -> VehicleAdapter:
        return VehicleAdapter(self.settings, connection=self.vehicle_connection or self.start_vehicle())


def build_devices(settings, *, free_ports: bool = False, sonar: bool = True, stereo: bool = True,
                  vehicle: bool = True, processes: bool = True) -> tuple[SimulatedPool | None, dict]:
    """The device factories for the workers (called in each worker's thread).

    ``processes``: the simulated sonar runs as its own process, as the real one does.
    The workstation's process and every process it starts keep freed memory for reuse
    (live/allocator.py).
    """
    keep_freed_memory()
    factories: dict = {}
    if settings["sim.enabled"]:
        pool = SimulatedPool(settings, free_ports=free_ports, processes=processes)
        if sonar:
            pool.prestart()
        if stereo:
            pool.prestart_camera()
        if sonar:
            factories["sonar"] = pool.sonar_adapter
        if stereo:
            factories["stereo"] = pool.camera_adapter
        if vehicle:
            factories["vehicle"] = pool.vehicle_adapter
        return pool, factories
    if sonar:
        factories["sonar"] = lambda: SonarAdapter(settings)
    if stereo:
        factories["stereo"] = lambda: CameraAdapter(settings)
    if vehicle:
        factories["vehicle"] = lambda: VehicleAdapter(settings)
    return None, factories
