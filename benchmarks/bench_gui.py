"""Workstation benchmark: the whole application live on the simulated pool.

Every simulated sensor runs (sonar 15 Hz over loopback TCP, stereo 15 fps at VGA,
telemetry 10 Hz over loopback MAVLink) with the 3D viewer on, and we measure:
- the worst UI event-loop stall (a 5 ms timer on the UI thread; stall = gap - 5 ms),
  target <= 50 ms, and for the three worst how the UI thread spent them (on a core,
  waiting for a core, asleep: its /proc schedstat);
- the sonar pane's update rate, target >= 15 Hz;
- the process CPU (all threads, simulators included) over the run, target < 150 %
  of one core on this 2-core machine.

With --replay the sensors are replayed from a recorded simulated session instead of
rendered on this machine, as real devices are external to the laptop: the sonar log
through `oaw sonar serve --replay` (the real protocol over loopback TCP, paced by the
fire's ping rate), the stereo frames through the camera's playback backend (JPEG
decoding in the workstation's process, as a UVC capture decodes), the telemetry from
the session's tlog at its recorded pace. The same figures are printed; the difference
to the live run is what rendering the pool costs.

Usage: QT_QPA_PLATFORM=offscreen .venv/bin/python benchmarks/bench_gui.py [--seconds 20]
       [--replay [--session DIR]] [--set slam.live=true]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from host_speed import host_speed_line, host_speed_probe

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


def _proc_cpu(pid: int) -> float:
    """utime + stime of one live process from /proc (seconds)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def thread_cpu(tid: int) -> float:
    try:
        fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _process_name(pid: int) -> str:
    """A short name for a child process from its command line (which module it runs)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return f"pid {pid}"
    text = " ".join(a.decode(errors="replace") for a in argv if a)
    for needle, name in (("sonar serve --sim", "simulated sonar"), ("sonar serve --replay", "sonar replay server"),
                         ("sim_camera_proc", "simulated camera"), ("render3d_proc", "3D renderer"),
                         ("multiprocessing", "worker child")):
        if needle in text:
            return name
    for word in text.split():
        if word.startswith("oaworkstation.") or word.startswith("from oaworkstation."):
            return word
    return text[-60:]


def child_cpu() -> dict[int, tuple[str, float]]:
    """CPU seconds of each live child process, with its name."""
    return {pid: (_process_name(pid), _proc_cpu(pid)) for pid in _children(os.getpid())}


def cpu_seconds() -> float:
    """CPU of this process and its live child processes (the simulated sonar server)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    total = r.ru_utime + r.ru_stime
    for child in _children(os.getpid()):
        total += _proc_cpu(child)
    return total


REPLAY_DURATION_S = 80.0  # longer than warm-up (every child up: up to ~40 s) + measured run: the tlog does not loop


def replayed_sensors(session: Path | None, tmp: Path) -> tuple[list[str], list]:
    """Settings that point the workstation at replayed sensors, and the replay server's process.

    Without ``session`` a pool survey at the live rates (stereo 15 fps VGA, sonar 15 Hz,
    telemetry 10 Hz) is simulated first (about a minute)."""
    import json
    import socket
    import subprocess

    oaw = [sys.executable, "-m", "oaworkstation"]
    if session is None:
        session = tmp / "replayed-session"
        print(f"bench_gui: simulating {REPLAY_DURATION_S:g} s of pool survey to replay ...", flush=True)
        subprocess.run([*oaw, "simulate", str(session), "--preset", "pool-survey", "--duration",
                        str(REPLAY_DURATION_S), "--stereo-rate", "15", "--sonar-rate", "15", "--telemetry-rate", "10",
                        "--quiet"], check=True)
    files = {name: info["files"] for name, info in json.loads((session / "session.json").read_text())["sensors"].items()}
    from oaworkstation.live.devices import free_port

    port, status_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_DGRAM)
    server = subprocess.Popen([*oaw, "sonar", "serve", "--replay", str(session / files["sonar"]["log"]),
                               "--port", str(port), "--status-port", str(status_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30.0
    while True:  # the replay server has loaded its pings and listens
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            break
        except OSError:
            if server.poll() is not None or time.monotonic() > deadline:
                server.kill()
                raise SystemExit(f"bench_gui: the replay server did not start (exit status {server.poll()})")
            time.sleep(0.1)
    settings = ["sim.enabled=false", "sonar.host=127.0.0.1", f"sonar.port={port}", f"sonar.status_port={status_port}",
                "camera.backend=playback", f"camera.playback_session={session}", "camera.playback_loop=true",
                f"vehicle.connection={session / files['telemetry']['tlog']}"]
    return settings, [server]


def watch_stalls(state: dict, clock, threshold_ms: float = 30.0) -> list:
    """A watchdog thread: when the UI probe has not ticked for ``threshold_ms``, the UI thread's
    Python stack (its last frames) and every other thread's innermost frame are noted.

    The sample is taken when the watchdog next holds the interpreter lock, so a stall
    spent waiting for that lock shows the UI thread where it waits."""
    import threading
    import traceback

    ui = threading.main_thread().ident
    stalls: list = []

    def where(frame) -> list[str]:
        return [f"{Path(f.filename).name}:{f.lineno}:{f.name}" for f in traceback.extract_stack(frame)[-3:]]

    def run() -> None:
        noted = None
        while state["phase"] != "done":
            time.sleep(0.002)
            if state["phase"] != "measure" or state["last"] is None:
                continue
            last = state["last"]
            late = clock.nsecsElapsed() * 1e-6 - last - 5.0  # as the probe counts a stall
            if late > threshold_ms and noted != last:
                noted = last
                frames = sys._current_frames()
                others = {t.name: where(frames[t.ident])[-1] for t in threading.enumerate()
                          if t.ident in frames and t.ident != ui and t is not threading.current_thread()}
                stalls.append((late, where(frames[ui]), others))

    threading.Thread(target=run, name="stall-watchdog", daemon=True).start()
    return stalls


def print_stalls(stalls: list, top: int = 8) -> None:
    from collections import Counter

    counts = Counter(s[1][-1] for s in stalls)
    print(f"  stalls > 30 ms    : {len(stalls)}; the UI thread's innermost frame: {counts.most_common(6)}")
    idle = ("wait", "select", "sleep", "recv", "accept", "_run", "_drain", "_stream", "readinto")
    for gap, ui, others in sorted(stalls, key=lambda s: -s[0])[:top]:
        busy = {k: v for k, v in others.items() if not any(w in v for w in idle)}
        print(f"    >= {gap:5.1f} ms  UI {' > '.join(ui)}" + (f"; busy: {busy}" if busy else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measured run after warm-up")
    ap.add_argument("--warmup", type=float, default=6.0,
                    help="start-up time not measured, at least; the run starts once every child is up as well")
    ap.add_argument("--max-warmup", type=float, default=90.0,
                    help="start measuring after this long even if a child is not up yet (it is then named)")
    ap.add_argument("--no-3d", action="store_true", help="without the open3d viewer")
    ap.add_argument("--without", action="append", default=[], choices=("sonar", "stereo", "vehicle"),
                    help="leave a device out (to see what each costs)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra setting")
    ap.add_argument("--replay", action="store_true",
                    help="replay the sensors from a recorded simulated session instead of rendering them")
    ap.add_argument("--session", type=Path, default=None,
                    help="with --replay: the session (stereo, sonar, telemetry) to replay; default: simulate one")
    ap.add_argument("--stall-stacks", action="store_true",
                    help="name where the UI thread was during each stall over 30 ms (a watchdog thread)")
    args = ap.parse_args(argv)
    probe_ms = host_speed_probe()

    from PyQt5.QtCore import QElapsedTimer, QSettings, QTimer
    from PyQt5.QtWidgets import QApplication

    sys.setswitchinterval(0.001)  # as oaworkstation.gui.app.run does
    app = QApplication.instance() or QApplication(sys.argv[:1])
    from oaworkstation.gui.app import apply_dark_palette
    from oaworkstation.gui.main_window import MainWindow
    from oaworkstation.live.devices import build_devices
    from oaworkstation.settings import Settings

    tmp = Path(tempfile.mkdtemp(prefix="oaw-bench-gui-"))
    replay, servers = replayed_sensors(args.session, tmp) if args.replay else ([], [])
    settings = Settings.load(None, [f"recording.directory={tmp}", "camera.fps=15", "camera.resolution=VGA",
                                    "sonar.ping_rate=high", "vehicle.telemetry_rate_hz=10", *replay, *args.set])
    apply_dark_palette(app)
    pool, factories = build_devices(settings, free_ports=True, sonar="sonar" not in args.without,
                                    stereo="stereo" not in args.without, vehicle="vehicle" not in args.without)
    win = MainWindow(settings, pool=pool, devices=factories,
                     qsettings=QSettings(str(tmp / "layout.ini"), QSettings.IniFormat), render3d=not args.no_3d)
    win.resize(1600, 1000)
    win.show()

    import threading

    state: dict = {"phase": "warmup", "worst_ms": 0.0, "gaps": [], "last": None}
    clock = QElapsedTimer()
    clock.start()
    probe = QTimer()
    probe.setInterval(5)

    # the UI thread's scheduler statistics (Linux): time on a core and time runnable but waiting
    # for one, so that each stall can be told apart as work, waiting for a core, or sleeping
    sched_path = Path(f"/proc/self/task/{threading.get_native_id()}/schedstat")
    state["sched"], state["splits"] = None, []

    def tick() -> None:
        now = clock.nsecsElapsed() * 1e-6
        try:
            on_cpu, waiting = (int(v) for v in sched_path.read_text().split()[:2])
        except (OSError, ValueError):
            on_cpu = waiting = 0
        if state["last"] is not None and state["phase"] == "measure":
            gap = now - state["last"] - 5.0
            state["gaps"].append(gap)
            state["worst_ms"] = max(state["worst_ms"], gap)
            if gap > 25.0 and state["sched"] is not None:
                state["splits"].append((gap, (on_cpu - state["sched"][0]) * 1e-6, (waiting - state["sched"][1]) * 1e-6))
        state["sched"] = (on_cpu, waiting)
        state["last"] = now

    probe.timeout.connect(tick)
    probe.start()
    stalls = watch_stalls(state, clock) if args.stall_stacks else None
    marks: dict = {}

    ui_tid = threading.get_native_id()

    def rx(name: str) -> int:
        w = win.workers.get(name)
        return w.latest.received if w is not None else 0

    def start_measure() -> None:
        state["phase"] = "measure"
        for t in win.throttles.values():
            t.draw_s_total, t.draw_s_max = 0.0, 0.0
        marks.update(t=time.monotonic(), cpu=cpu_seconds(), ui_cpu=thread_cpu(ui_tid), sonar=win.sonar_pane.draws,
                     stereo=win.stereo_pane.draws, stereo_rx=rx("stereo"), sonar_rx=rx("sonar"), tele=rx("vehicle"),
                     renders=win.render_worker.frames if win.render_worker else 0, children=child_cpu())

    def stop_measure() -> None:
        state["phase"] = "done"
        dt = time.monotonic() - marks["t"]
        after = child_cpu()
        marks["child_pct"] = sorted(((name, 100.0 * (cpu - marks["children"].get(pid, (name, 0.0))[1]) / dt)
                                     for pid, (name, cpu) in after.items()), key=lambda x: -x[1])
        marks.update(dt=dt, cpu_pct=100.0 * (cpu_seconds() - marks["cpu"]) / dt,
                     ui_pct=100.0 * (thread_cpu(ui_tid) - marks["ui_cpu"]) / dt,
                     draws={n: (t.draw_s_total / max(t.draws, 1) * 1000, t.draw_s_max * 1000)
                            for n, t in win.throttles.items()},
                     sonar_hz=(win.sonar_pane.draws - marks["sonar"]) / dt,
                     sonar_rx_hz=(rx("sonar") - marks["sonar_rx"]) / dt,
                     stereo_hz=(win.stereo_pane.draws - marks["stereo"]) / dt,
                     stereo_rx_hz=(rx("stereo") - marks["stereo_rx"]) / dt,
                     tele_hz=(rx("vehicle") - marks["tele"]) / dt,
                     renders=(win.render_worker.frames if win.render_worker else 0) - marks["renders"])
        win.close()
        app.quit()

    def children_up() -> list[str]:
        """The helper processes that are not working yet (the steady state a dive runs in: on this
        host their start, importing open3d, pycolmap and the sensors' twins, takes 10-30 s)."""
        waiting = []
        if win.render_worker is not None and win.render_worker.frames == 0 and not win.render_worker.error:
            waiting.append("3D renderer")
        for name, child in (("coarse model", win.coarse_model), ("live SLAM", win.live_slam)):
            if child is not None and not child._ready and child.last_error is None:
                waiting.append(name)
        if settings["slam.live"] and win.live_slam is None:
            waiting.append("live SLAM")
        if settings["model.live"] and win.coarse_model is None:
            waiting.append("coarse model")
        if "sonar" not in args.without and rx("sonar") == 0:
            waiting.append("sonar")
        if "stereo" not in args.without and rx("stereo") == 0:
            waiting.append("stereo")
        return waiting

    def begin_when_up() -> None:
        elapsed = clock.nsecsElapsed() * 1e-9
        waiting = children_up()
        if waiting and elapsed < args.max_warmup:
            QTimer.singleShot(250, begin_when_up)
            return
        marks["warmup_s"], marks["not_up"] = elapsed, waiting
        start_measure()
        QTimer.singleShot(int(args.seconds * 1000), stop_measure)

    QTimer.singleShot(int(args.warmup * 1000), begin_when_up)
    app.exec_()
    win.shutdown()
    for server in servers:
        server.terminate()
        server.wait(10)

    import numpy as np

    gaps = np.array(state["gaps"]) if state["gaps"] else np.zeros(1)
    worst = state["worst_ms"]
    print(f"bench_gui: {marks['dt']:.1f} s measured after {marks['warmup_s']:.1f} s warm-up (every child up"
          + (f"; still not up: {', '.join(marks['not_up'])}" if marks["not_up"] else "") + "), 2-core machine, "
          f"3D viewer {'off' if args.no_3d else 'on'}, sensors {'replayed' if args.replay else 'simulated live'}, "
          f"live SLAM {'on' if settings['slam.live'] else 'off'}")
    print(f"  {host_speed_line(probe_ms)}")
    print(f"  devices           : {', '.join(f'{n} {h.state}' for n, h in sorted(win.health.devices.items()))}")
    print(f"  UI stall worst    : {worst:7.1f} ms   (target <= 50 ms, ratio {worst / 50.0:.2f}); "
          f"p99 {np.percentile(gaps, 99):.1f} ms, median {np.median(gaps):.2f} ms")
    print(f"  sonar pane        : {marks['sonar_hz']:7.1f} Hz   (target >= 15 Hz, ratio {marks['sonar_hz'] / 15:.2f}); "
          f"pings received {marks['sonar_rx_hz']:.1f} Hz")
    print(f"  stereo pane       : {marks['stereo_hz']:7.1f} Hz   (camera 15 fps, ratio {marks['stereo_hz'] / 15:.2f}); "
          f"frames received {marks['stereo_rx_hz']:.1f} Hz")
    print(f"  telemetry         : {marks['tele_hz']:7.1f} Hz   (sensor 10 Hz, ratio {marks['tele_hz'] / 10:.2f})")
    print(f"  3D renders        : {marks['renders']} on demand ({marks['renders'] / marks['dt']:.2f} /s)")
    print(f"  UI thread CPU     : {marks['ui_pct']:7.1f} %    (the event loop's own work)")
    print("  UI draw time      : " + ", ".join(f"{n} mean {a:.1f} / max {b:.1f} ms"
                                             for n, (a, b) in sorted(marks["draws"].items())))
    la = os.getloadavg()
    print(f"  machine load      : {la[0]:.1f} {la[1]:.1f} {la[2]:.1f} (1/5/15 min; > 2 means other work competes)")
    print(f"  process CPU       : {marks['cpu_pct']:7.1f} %    (target < 150 %, ratio {marks['cpu_pct'] / 150:.2f}; "
          f"simulators or the replay server process included)")
    print("  child processes   : " + (", ".join(f"{n} {c:.0f} %" for n, c in marks["child_pct"]) or "none")
          + f"; the workstation's own process {marks['cpu_pct'] - sum(c for _, c in marks['child_pct']):.0f} %")
    for gap, work, queued in sorted(state["splits"], key=lambda x: -x[0])[:3]:
        print(f"  a {gap:5.1f} ms stall: UI thread on a core {work:5.1f} ms, waiting for a core {queued:5.1f} ms, "
              f"asleep (the interpreter lock, I/O) {max(gap + 5.0 - work - queued, 0.0):5.1f} ms")
    if stalls is not None:
        print_stalls(stalls)
    errors = [text for _, level, text in win.log.lines if level in ("ERROR", "WARNING")]
    if errors:
        print(f"  log warnings      : {len(errors)}; " + " | ".join(errors[-4:])[:400])
    # the sonar pane cannot outrun the 15 Hz fire: 3 % below it is the count's window edge, not a lost ping
    checks = {"stall": worst <= 50, "sonar rate": marks["sonar_hz"] >= 15 * 0.97, "CPU": marks["cpu_pct"] < 150}
    missed = [name for name, ok in checks.items() if not ok]
    print(f"  verdict           : {'MISS (' + ', '.join(missed) + ')' if missed else 'PASS'}"
          f" of: {', '.join(checks)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
