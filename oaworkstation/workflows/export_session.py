"""`oaw export`: a session as a video people open elsewhere, with an .ass subtitle file of the telemetry.

Each stereo frame in [from, to] becomes one video frame at the recording's
stereo rate: the left image, the sonar fan of the nearest ping (sonar/fan.FanMapper,
with the ping's cylinder-like echoes ringed, sonar/detect.py) and a HUD of the
nearest vehicle state (time, depth, heading, roll, pitch). Streams are paired by
host wall-clock stamps. The .ass file (Advanced SubStation Alpha, the format
ROV pilots' ground-control software writes beside its videos) has one Dialogue
event per video frame with the same telemetry, so players show it in sync.
Both files are written beside each other as ``.part`` and renamed at the end.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from oaworkstation.errors import UsageError
from oaworkstation.progress import Progress

FAN_SIZE_FACTOR = 1.0  # the fan pane is as tall as the image, 1.6 times as wide


@dataclass
class TelemetrySample:
    wall_s: float
    depth_m: float
    heading_deg: float
    roll_deg: float
    pitch_deg: float


def _telemetry(session) -> list[TelemetrySample]:
    if not session.has("telemetry"):
        return []
    out = []
    try:
        for st in session.telemetry():
            out.append(TelemetrySample(float(st.time_unix), float(st.depth_m or 0.0), float(st.heading_deg or 0.0),
                                       float(st.roll_deg or 0.0), float(st.pitch_deg or 0.0)))
    except (OSError, ValueError) as exc:
        raise UsageError(f"{session.file('telemetry', 'tlog')}: {exc}") from None
    return out


def _ping_stamps(session) -> tuple[np.ndarray, list]:
    """Wall times of every ping and the pings (kept: a 2-minute log is a few hundred MB at most)."""
    if not session.has("sonar"):
        return np.zeros(0), []
    pings = []
    try:
        for received in session.sonar_pings():
            pings.append(received)
    except (OSError, ValueError) as exc:
        raise UsageError(f"{session.file('sonar', 'log')}: {exc}") from None
    return np.array([p.stamp.wall_ns * 1e-9 for p in pings]), pings


def _ass_time(t: float) -> str:
    cs = int(round(max(t, 0.0) * 100))
    h, rem = divmod(cs, 360000)
    m, rem = divmod(rem, 6000)
    s, cs = divmod(rem, 100)
    return f"{h}:{m:02d}:{s:02d}.{cs:02d}"


ASS_HEADER = """[Script Info]
ScriptType: v4.00+
PlayResX: {w}
PlayResY: {h}
Title: oaworkstation telemetry

[V4+ Styles]
Format: Name, Fontname, Fontsize, PrimaryColour, SecondaryColour, OutlineColour, BackColour, Bold, Italic, Underline, StrikeOut, ScaleX, ScaleY, Spacing, Angle, BorderStyle, Outline, Shadow, Alignment, MarginL, MarginR, MarginV, Encoding
Style: Telemetry,DejaVu Sans,18,&H00FFFFFF,&H00FFFFFF,&H00000000,&H80000000,0,0,0,0,100,100,0,0,1,2,0,1,10,10,10,1

[Events]
Format: Layer, Start, End, Style, Name, MarginL, MarginR, MarginV, Effect, Text
"""


def telemetry_text(t_s: float, sample: TelemetrySample | None) -> str:
    if sample is None:
        return f"t {t_s:7.2f} s  (no telemetry)"
    return (f"t {t_s:7.2f} s  depth {sample.depth_m:5.2f} m  heading {sample.heading_deg:5.1f} deg  "
            f"roll {sample.roll_deg:+5.1f}  pitch {sample.pitch_deg:+5.1f}")


def _draw_hud(image: np.ndarray, text: str) -> None:
    h = image.shape[0]
    cv2.rectangle(image, (0, h - 26), (image.shape[1], h), (0, 0, 0), -1)
    cv2.putText(image, text, (6, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def export_session(session_root: str | Path, out_video: str | Path, *, start_s: float | None = None,
                   stop_s: float | None = None, quiet: bool = False) -> dict:
    """Write OUT.mp4 and OUT.ass (same stem); returns counts for the command to print."""
    from oaworkstation.sensors.zed.exif import MetadataError
    from oaworkstation.sonar.detect import detect_cylinder_echoes
    from oaworkstation.sonar.fan import FanMapper
    from oaworkstation.workflows.model_session import open_stereo

    session, reader, _ = open_stereo(session_root)
    out_video = Path(out_video)
    out_ass = out_video.with_suffix(".ass")
    times = reader.times_s()
    t0 = float(times[0])
    rel = times - t0
    lo = 0.0 if start_s is None else float(start_s)
    hi = float(rel[-1]) if stop_s is None else float(stop_s)
    if hi < lo:
        raise UsageError(f"--to {hi:g} is before --from {lo:g}")
    positions = np.flatnonzero((rel >= lo - 1e-9) & (rel <= hi + 1e-9))
    if positions.size == 0:
        raise UsageError(f"no stereo frame between {lo:g} s and {hi:g} s (the session has 0-{rel[-1]:.2f} s)")
    rate = float((session.sensors.get("stereo") or {}).get("rate_hz") or 0.0)
    if not rate > 0:
        rate = 1.0 / float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    wall = reader.wall_ns * 1e-9
    telemetry = _telemetry(session)
    tel_wall = np.array([s.wall_s for s in telemetry])
    ping_wall, pings = _ping_stamps(session)

    first = reader.load(int(positions[0]))
    h, w = first.left.shape[:2]
    fan_w = int(round(h * 1.6 * FAN_SIZE_FACTOR)) // 2 * 2
    size = (w + (fan_w if pings else 0), h)
    mapper = None
    out_video.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{out_video.name}.", suffix=".part", dir=out_video.parent))
    try:
        tmp_video = tmp_dir / out_video.name
        writer = cv2.VideoWriter(str(tmp_video), cv2.VideoWriter.fourcc(*"mp4v"), rate, size)
        if not writer.isOpened():
            raise UsageError(f"{out_video}: OpenCV cannot open an MP4 writer here")
        events = []
        try:
            with Progress(len(positions), "frames", command="export", quiet=quiet, unit="frame") as progress:
                for n, pos in enumerate(positions):
                    try:
                        frame = first if n == 0 else reader.load(int(pos))
                    except MetadataError as exc:
                        raise UsageError(str(exc)) from None
                    canvas = np.zeros((h, size[0], 3), np.uint8)
                    canvas[:, :w] = frame.left
                    if pings:
                        k = int(np.argmin(np.abs(ping_wall - wall[pos])))
                        ping = pings[k].ping
                        if mapper is None:
                            mapper = FanMapper(ping.bearings_deg, ping.image.shape[0], ping.range_resolution_m,
                                               size=(fan_w, h))
                        fan = mapper.render_ping(ping)
                        for echo in detect_cylinder_echoes(ping.image.astype(np.float32), ping.bearings_deg,
                                                           ping.range_resolution_m)[:5]:
                            u, v = mapper.polar_to_pixel(echo.range_m, echo.azimuth_deg)
                            cv2.circle(fan, (int(u), int(v)), 8, (255, 255, 255), 1, cv2.LINE_AA)
                        canvas[:, w:] = fan[..., ::-1]
                    sample = None
                    if telemetry:
                        sample = telemetry[int(np.argmin(np.abs(tel_wall - wall[pos])))]
                    t_rel = float(rel[pos])
                    text = telemetry_text(t_rel, sample)
                    _draw_hud(canvas, text)
                    writer.write(canvas)
                    start = n / rate
                    events.append(f"Dialogue: 0,{_ass_time(start)},{_ass_time(start + 1.0 / rate)},Telemetry,,0,0,0,,"
                                  f"{text}")
                    progress.update()
        finally:
            writer.release()
        (tmp_dir / out_ass.name).write_text(ASS_HEADER.format(w=size[0], h=size[1]) + "\n".join(events) + "\n")
        os.replace(tmp_video, out_video)
        os.replace(tmp_dir / out_ass.name, out_ass)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return {"video": str(out_video), "subtitles": str(out_ass), "frames": int(len(positions)), "fps": rate,
            "size": list(size), "events": len(events), "from_s": lo, "to_s": hi,
            "sonar": bool(pings), "telemetry": bool(telemetry)}
