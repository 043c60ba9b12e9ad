"""The simulated ZED2 in a process of its own, streaming its frames over a pipe (Qt-free).

Rendering the pool's stereo pair is heavy numpy work, much of which holds the
interpreter lock (measured: with the simulated camera in the workstation's
process the UI's worst event-loop stall is ~100 ms, without it < 50 ms). Like
the real camera on its USB link, the simulated one therefore runs apart: the
child owns a ``SimulatedStereoCamera`` and a capture loop and sends every
StereoFrame (stamped on the host's monotonic clock, shared by all processes);
the workstation's adapter hands them to its worker exactly as a capture thread
does. Settings go the other way and are answered with the applied values.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Any


def main() -> None:
    """Child entry: argv = preset seed duration_s resolution fps. Protocol on the original stdout."""
    from oaworkstation.live.child_process import PipeConnection

    preset, seed, duration, resolution, fps = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], \
        float(sys.argv[5])
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # nothing else may write into the protocol stream
    conn = PipeConnection(sys.stdin.buffer, proto_out)
    send_lock = threading.Lock()

    def send(obj: Any) -> None:
        with send_lock:
            conn.send(obj)

    try:
        import cv2

        from oaworkstation.sensors.zed.backends import open_camera
        from oaworkstation.sim.scenario import PoolScenario

        # one thread: beside the workstation on a laptop the cores are the limit, not this
        # frame's latency, and the second eye's thread and OpenCV's pool cost more CPU than
        # they save in time (a VGA pair: 44 ms CPU on one thread, 69 ms with both)
        cv2.setNumThreads(1)
        scenario = PoolScenario.from_preset(preset, seed=seed, duration_s=duration)
        camera = open_camera("sim", scenario=scenario, resolution=resolution, fps=fps, render_threads=False)
        camera.open()
    except Exception as exc:
        send(("error", f"{type(exc).__name__}: {exc}"))
        return
    send(("ready", camera.info()))
    from oaworkstation.live.devices import CAMERA_SIMULATOR_NICENESS
    from oaworkstation.live.thread_priority import nice_below_parent

    nice_below_parent(CAMERA_SIMULATOR_NICENESS)  # streaming: below the sonar twin (live/devices.py)
    stop = threading.Event()

    def commands() -> None:
        while not stop.is_set():
            try:
                msg = conn.recv()
            except (EOFError, OSError, ValueError):
                break
            if msg is None:
                break
            kind, payload = msg
            if kind == "set":
                try:
                    applied = camera.set(**payload)
                    send(("applied", True, "", applied))
                except Exception as exc:
                    send(("applied", False, str(exc), None))
            elif kind == "info":
                send(("info", camera.info()))
        stop.set()

    threading.Thread(target=commands, name="sim-camera-commands", daemon=True).start()
    try:
        while not stop.is_set():
            try:
                frame = camera.grab(0.5)
            except Exception as exc:
                send(("grab_error", str(exc)))
                continue
            if frame is not None:
                send(("frame", frame))
    except (BrokenPipeError, OSError):
        pass
    finally:
        stop.set()
        camera.close()
