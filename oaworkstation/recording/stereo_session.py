"""Stereo frames in a session folder: the crash-safe writer, the index rebuild, the reader.

Layout (relative to the session root)::

    stereo/left/NNNNNN.jpg     left eye, JPEG + EXIF (sensors/zed/exif.py)
    stereo/right/NNNNNN.jpg    right eye, same metadata
    stereo/index.csv           frame_index,monotonic_ns,wall_ns,left,right
    stereo/calibration.json    our calibration file (sensors/zed/calibration.py)
    stereo/SN<serial>.conf     the camera's factory file, when known

Crash safety: every JPEG is written to ``.part`` and renamed, and a frame's
index row is appended (one ``write`` on an O_APPEND descriptor) only after both
of its files exist. After a kill -9 every finished frame is a complete pair of
files; the index may miss the last rows (or end in half a row), and
:func:`rebuild_index` recreates it from the files alone (their EXIF holds the
stamps). The reader tolerates a torn last row and works without an index.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from oaworkstation.fileio import write_bytes_atomic, write_text_atomic
from oaworkstation.recording.writer_pool import WriterPool
from oaworkstation.sensors.zed.exif import (
    MetadataError,
    build_metadata,
    decode_jpeg,
    encode_jpeg,
    parse_metadata,
    read_metadata,
    stamp_of,
)
from oaworkstation.sensors.zed.types import StereoFrame
from oaworkstation.timebase import Stamp

log = logging.getLogger(__name__)

INDEX_COLUMNS = ("frame_index", "monotonic_ns", "wall_ns", "left", "right")
STEREO_DIR = "stereo"
_FRAME_NAME = re.compile(r"^(\d+)\.jpg$")


def frame_file_name(frame_index: int) -> str:
    return f"{int(frame_index):06d}.jpg"


def _write_atomic(path: Path, data: bytes, fsync: bool) -> None:
    write_bytes_atomic(path, data, fsync=fsync)


def _index_line(frame_index: int, stamp: Stamp, left: str, right: str) -> str:
    return f"{int(frame_index)},{int(stamp.monotonic_ns)},{int(stamp.wall_ns)},{left},{right}\n"


@dataclass(frozen=True)
class StereoIndexEntry:
    """One row of stereo/index.csv: a finished frame pair and its host receive stamp."""

    frame_index: int
    stamp: Stamp
    left: Path
    right: Path


# --------------------------------------------------------------------------- writer
class StereoSessionWriter:
    """Writes stereo frames as JPEG+EXIF pairs through a :class:`WriterPool`.

    ``write(frame)`` never waits for the disk (except with policy ``block``);
    it returns False when the frame was dropped, and the drop is counted in
    :meth:`stats` and listed in ``dropped_indices``.
    """

    def __init__(self, session_root: str | Path, *, jpeg_quality: int = 90, threads: int = 2,
                 queue_frames: int = 256, policy: str = "drop-newest", sensor_dir: str = STEREO_DIR,
                 fsync: bool = False, camera: dict | None = None, queue_mb: float | None = 1024.0):
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {jpeg_quality}")
        self.root = Path(session_root)
        self.dir = self.root / sensor_dir
        self.left_dir, self.right_dir = self.dir / "left", self.dir / "right"
        self.left_dir.mkdir(parents=True, exist_ok=True)
        self.right_dir.mkdir(parents=True, exist_ok=True)
        self.index_path = self.dir / "index.csv"
        self.quality, self.fsync, self.camera = int(jpeg_quality), fsync, dict(camera or {})
        new = not self.index_path.exists() or self.index_path.stat().st_size == 0
        self._index_fd = os.open(self.index_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if new:
            os.write(self._index_fd, (",".join(INDEX_COLUMNS) + "\n").encode())
        self._lock = threading.Lock()
        self.dropped_indices: list[int] = []
        self.failed_indices: list[int] = []
        self.written = 0
        self._closed = False
        self._pool: WriterPool[StereoFrame] = WriterPool(
            self._write_pair, threads=threads, queue_size=queue_frames, policy=policy,
            on_done=self._append_index, on_error=self._failed, on_drop=self._dropped, name="stereo-writer",
            cost=lambda f: f.left.nbytes + f.right.nbytes, max_cost=None if queue_mb is None else queue_mb * 2**20)

    @classmethod
    def from_settings(cls, session_root: str | Path, settings, camera: dict | None = None) -> "StereoSessionWriter":
        """A writer configured by the ``recording.*`` settings (recording/params.py)."""
        return cls(session_root, jpeg_quality=settings["recording.jpeg_quality"],
                   threads=settings["recording.writer_threads"], queue_frames=settings["recording.queue_frames"],
                   policy=settings["recording.drop_policy"], fsync=settings["recording.fsync"], camera=camera,
                   queue_mb=settings["recording.queue_mb"])

    @property
    def sensor_dir(self) -> str:
        return self.dir.relative_to(self.root).as_posix()

    def files(self) -> dict[str, str]:
        d = self.sensor_dir
        return {"index": f"{d}/index.csv", "left": f"{d}/left", "right": f"{d}/right",
                "calibration": f"{d}/calibration.json"}

    def write(self, frame: StereoFrame, timeout: float | None = None) -> bool:
        """Queue one frame (usable directly as a CaptureThread callback)."""
        return self._pool.submit(frame, timeout)

    __call__ = write

    def _write_pair(self, frame: StereoFrame) -> tuple[str, str]:
        md = frame.metadata if frame.metadata.get("schema_version") else build_metadata(
            frame.index, frame.stamp, camera=self.camera)
        name = frame_file_name(frame.index)
        left_rel, right_rel = f"left/{name}", f"right/{name}"
        left_jpg = encode_jpeg(frame.left, md, self.quality)
        right_jpg = encode_jpeg(frame.right, md, self.quality)
        try:
            _write_atomic(self.right_dir / name, right_jpg, self.fsync)
            _write_atomic(self.left_dir / name, left_jpg, self.fsync)
        except BaseException:
            for p in (self.right_dir / (name + ".part"), self.left_dir / (name + ".part")):
                p.unlink(missing_ok=True)
            raise
        return left_rel, right_rel

    def _append_index(self, frame: StereoFrame, files: tuple[str, str]) -> None:
        line = _index_line(frame.index, frame.stamp, *files).encode()
        with self._lock:
            os.write(self._index_fd, line)  # one write: a crash leaves whole rows or a torn last one
            self.written += 1

    def _dropped(self, frame: StereoFrame) -> None:
        with self._lock:
            self.dropped_indices.append(int(frame.index))

    def _failed(self, frame: StereoFrame, exc: BaseException) -> None:
        log.error("stereo frame %s not written: %s", frame.index, exc)
        with self._lock:
            self.failed_indices.append(int(frame.index))

    def stats(self) -> dict:
        s = self._pool.stats()
        with self._lock:
            s.update(written=self.written, dropped_indices=list(self.dropped_indices),
                     failed_indices=list(self.failed_indices))
        return s

    def flush(self, timeout: float | None = None) -> bool:
        return self._pool.flush(timeout)

    def close(self, timeout: float | None = None) -> dict:
        """Drain the pool, then rewrite the index sorted by frame (atomically)."""
        if self._closed:
            return self.stats()
        self._pool.close(timeout)
        os.close(self._index_fd)
        self._closed = True
        entries, problems = read_index(self.index_path, self.dir)
        for p in problems:
            log.warning("%s", p)
        write_index(self.index_path, entries, self.dir)
        return self.stats()

    def __enter__(self) -> "StereoSessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- index
def write_index(path: Path, entries: list[StereoIndexEntry], stereo_dir: Path) -> None:
    buf = io.StringIO()
    buf.write(",".join(INDEX_COLUMNS) + "\n")
    for e in sorted(entries, key=lambda e: e.frame_index):
        buf.write(_index_line(e.frame_index, e.stamp, e.left.relative_to(stereo_dir).as_posix(),
                              e.right.relative_to(stereo_dir).as_posix()))
    write_text_atomic(path, buf.getvalue())


def read_index(path: Path, stereo_dir: Path) -> tuple[list[StereoIndexEntry], list[str]]:
    """Rows of index.csv (sorted, duplicates removed) and the problems found, by row number."""
    problems: list[str] = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MetadataError(f"{path}: cannot read: {exc}") from None
    lines = text.split("\n")
    torn_last = bool(lines) and lines[-1] != ""  # a crash mid-append leaves a line without "\n"
    rows = list(csv.reader(lines[:-1] if not torn_last else lines))
    if not rows or tuple(c.strip() for c in rows[0]) != INDEX_COLUMNS:
        raise MetadataError(f"{path}: row 1: header must be {','.join(INDEX_COLUMNS)}")
    by_index: dict[int, StereoIndexEntry] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        last = torn_last and n == len(rows)
        try:
            if len(row) != len(INDEX_COLUMNS):
                raise ValueError(f"{len(row)} fields instead of {len(INDEX_COLUMNS)}")
            fi, mono, wall = int(row[0]), int(row[1]), int(row[2])
            if fi < 0:
                raise ValueError("negative frame_index")
            left, right = stereo_dir / row[3], stereo_dir / row[4]
        except ValueError as exc:
            problems.append(f"{path}: row {n}: {'torn last row ' if last else ''}skipped: {exc}")
            continue
        if last:
            problems.append(f"{path}: row {n}: last row has no line end (interrupted recording); kept")
        by_index[fi] = StereoIndexEntry(fi, Stamp(mono, wall), left, right)
    return [by_index[k] for k in sorted(by_index)], problems


def _frame_names(left_dir: Path) -> set[str]:
    return {p.name for p in left_dir.glob("*.jpg") if _FRAME_NAME.match(p.name)} if left_dir.is_dir() else set()


def scan_frames(stereo_dir: Path, names: set[str] | None = None) -> tuple[list[StereoIndexEntry], list[str]]:
    """Finished frame pairs found in left/ and right/ (or only ``names``), stamped from their EXIF."""
    stereo_dir = Path(stereo_dir)
    problems: list[str] = []
    entries: list[StereoIndexEntry] = []
    left_dir, right_dir = stereo_dir / "left", stereo_dir / "right"
    for name in sorted(_frame_names(left_dir) if names is None else names):
        m = _FRAME_NAME.match(name)
        if not m:
            continue
        left, right = left_dir / name, right_dir / name
        if not right.is_file():
            problems.append(f"{right}: missing right image; frame {int(m.group(1))} skipped")
            continue
        try:
            md = read_metadata(left)
            read_metadata(right)
            stamp = stamp_of(md, str(left))
        except MetadataError as exc:
            problems.append(f"{exc}; frame skipped")
            continue
        entries.append(StereoIndexEntry(int(m.group(1)), stamp, left, right))
    return entries, problems


def rebuild_index(session_root: str | Path, sensor_dir: str = STEREO_DIR) -> tuple[int, list[str]]:
    """Recreate stereo/index.csv from the image files alone (after a crash).

    Removes unfinished ``.part`` files. Returns (frames indexed, problems).
    """
    stereo_dir = Path(session_root) / sensor_dir
    if not stereo_dir.is_dir():
        raise MetadataError(f"{stereo_dir}: no stereo folder")
    for part in list(stereo_dir.glob("left/*.part")) + list(stereo_dir.glob("right/*.part")):
        part.unlink(missing_ok=True)
    entries, problems = scan_frames(stereo_dir)
    write_index(stereo_dir / "index.csv", entries, stereo_dir)
    return len(entries), problems


# --------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class SkippedFrame:
    path: Path
    reason: str


class StereoSessionReader:
    """The stereo frames of a session: listing with stamps, ``load``, tolerant iteration.

    ``load(i)`` takes a position in the listing (0..len-1); ``frame(frame_index)``
    takes a recorded frame number (they differ only when frames were dropped).
    Iteration skips unusable frames (corrupt JPEG, missing EXIF, newer metadata
    schema), reports each by file name through ``on_skip``/logging and lists them
    in ``skipped``.
    """

    def __init__(self, session_root: str | Path, *, on_skip: Callable[[SkippedFrame], None] | None = None):
        root = Path(session_root)
        self.root = root
        self.on_skip = on_skip
        self.skipped: list[SkippedFrame] = []
        self.problems: list[str] = []
        files = {}
        manifest = root / "session.json"
        if manifest.is_file():
            try:
                files = json.loads(manifest.read_text()).get("sensors", {}).get("stereo", {}).get("files", {})
            except (OSError, ValueError):
                self.problems.append(f"{manifest}: unreadable manifest; using the default stereo layout")
        self.index_path = root / files.get("index", f"{STEREO_DIR}/index.csv")
        self.dir = self.index_path.parent
        self.left_dir = root / files.get("left", f"{STEREO_DIR}/left")
        self.right_dir = root / files.get("right", f"{STEREO_DIR}/right")
        self.calibration_path = root / files.get("calibration", f"{STEREO_DIR}/calibration.json")
        if not self.dir.is_dir():
            raise MetadataError(f"{self.dir}: the session has no stereo folder")
        if self.index_path.is_file():
            self.entries, probs = read_index(self.index_path, self.dir)
            # Frames finished after the last index row (a crash) are still listed, from their EXIF.
            extra = _frame_names(self.left_dir) - {e.left.name for e in self.entries}
            if extra:
                found, more = scan_frames(self.dir, extra)
                if found:
                    probs.append(f"{self.index_path}: {len(found)} finished frames are not in the index "
                                 f"(interrupted recording?); listed from their EXIF; "
                                 f"`oaw zed rebuild-index` rewrites it")
                probs.extend(more)
                self.entries = sorted(self.entries + found, key=lambda e: e.frame_index)
        else:
            self.entries, probs = scan_frames(self.dir)
            probs.insert(0, f"{self.index_path}: missing; frames listed from the image files")
        self.problems.extend(probs)
        for p in self.problems:
            log.warning("%s", p)
        self._by_index = {e.frame_index: i for i, e in enumerate(self.entries)}

    # listing -------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.entries)

    @property
    def frame_indices(self) -> np.ndarray:
        return np.array([e.frame_index for e in self.entries], dtype=np.int64)

    @property
    def monotonic_ns(self) -> np.ndarray:
        return np.array([e.stamp.monotonic_ns for e in self.entries], dtype=np.int64)

    @property
    def wall_ns(self) -> np.ndarray:
        return np.array([e.stamp.wall_ns for e in self.entries], dtype=np.int64)

    def times_s(self, epoch_monotonic_ns: int | None = None) -> np.ndarray:
        """Seconds since the session epoch (or since the first frame without one)."""
        if epoch_monotonic_ns is None:
            epoch_monotonic_ns = self._epoch_monotonic_ns()
        return (self.monotonic_ns - int(epoch_monotonic_ns)) * 1e-9

    def _epoch_monotonic_ns(self) -> int:
        try:
            ep = json.loads((self.root / "session.json").read_text())["epoch"]["monotonic_ns"]
            return int(ep)
        except (OSError, ValueError, KeyError, TypeError):
            return int(self.entries[0].stamp.monotonic_ns) if self.entries else 0

    def nearest(self, monotonic_ns: int) -> int:
        """Position of the frame whose stamp is nearest to a host monotonic time."""
        if not self.entries:
            raise IndexError("no stereo frames")
        return int(np.argmin(np.abs(self.monotonic_ns - int(monotonic_ns))))

    # loading -------------------------------------------------------------------
    def entry(self, position: int) -> StereoIndexEntry:
        return self.entries[position]

    def load(self, position: int) -> StereoFrame:
        """Both images and the metadata; raises MetadataError naming the bad file."""
        e = self.entries[position]
        imgs, mds = [], []
        for path in (e.left, e.right):
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise MetadataError(f"{path}: cannot read: {exc}") from None
            mds.append(parse_metadata(data, str(path)))
            imgs.append(decode_jpeg(data, str(path)))
        if imgs[0].shape != imgs[1].shape:
            raise MetadataError(f"{e.right}: size {imgs[1].shape[1::-1]} differs from the left image "
                                f"{imgs[0].shape[1::-1]}")
        return StereoFrame(e.frame_index, imgs[0], imgs[1], e.stamp, mds[0])

    def frame(self, frame_index: int) -> StereoFrame:
        try:
            return self.load(self._by_index[int(frame_index)])
        except KeyError:
            raise IndexError(f"{self.index_path}: no frame {frame_index}") from None

    def metadata(self, position: int) -> dict:
        """Only the left image's metadata (reads the file head, no decoding)."""
        return read_metadata(self.entries[position].left)

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[StereoFrame]:
        for i in range(start, len(self.entries) if stop is None else min(stop, len(self.entries))):
            try:
                yield self.load(i)
            except MetadataError as exc:
                e = self.entries[i]
                skip = SkippedFrame(e.right if str(e.right) in str(exc) else e.left, str(exc))
                self.skipped.append(skip)
                log.warning("skipping stereo frame %d: %s", self.entries[i].frame_index, exc)
                if self.on_skip is not None:
                    self.on_skip(skip)

    def __iter__(self) -> Iterator[StereoFrame]:
        return self.iter_frames()

    # calibration ---------------------------------------------------------------
    def calibration(self, resolution: str | None = None):
        """The session's StereoCalibration: stereo/calibration.json, else the factory
        SN<serial>.conf beside it (at the frames' resolution)."""
        from oaworkstation.geometry.stereo import CalibrationError
        from oaworkstation.sensors.zed.calibration import load_calibration

        if self.calibration_path.is_file():
            return load_calibration(self.calibration_path, resolution)
        confs = sorted(self.dir.glob("SN*.conf"))
        if confs:
            return load_calibration(confs[0], resolution or self._resolution())
        raise CalibrationError(f"{self.calibration_path}: missing, and no SN<serial>.conf in {self.dir}")

    def factory_calibration(self, resolution: str | None = None):
        from oaworkstation.geometry.stereo import CalibrationError
        from oaworkstation.sensors.zed.calibration import load_calibration

        confs = sorted(self.dir.glob("SN*.conf"))
        if not confs:
            raise CalibrationError(f"{self.dir}: no factory SN<serial>.conf")
        return load_calibration(confs[0], resolution or self._resolution())

    def _resolution(self) -> str | None:
        for i in range(min(len(self.entries), 5)):
            try:
                res = self.metadata(i).get("camera", {}).get("resolution")
                if res:
                    return res
            except MetadataError:
                continue
        return None
