"""Target marks: where an operator (or a detector) saw an opto-acoustic target.

A mark is one target seen in one frame of one sensor:
- sensor "sonar": ``frame`` is the ping's position in the session's sonar log;
  the position is polar (range_m, azimuth_deg) and, when it was clicked on the
  fan image, the fan pixel it came from;
- sensor "left" / "right": ``frame`` is the stereo frame index; the position is
  a pixel (u, v) in that image.
Every mark keeps what was marked (``position``) apart from what refinement made
of it (``refined``), with the refined position's uncertainty, so nothing is
lost and the operator can see what the refinement moved. The model is Qt-free:
the GUI observes a :class:`MarkSet` and the pipeline reads the same file
(session marks.json).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from oaworkstation.fileio import write_json_atomic

MARKS_SCHEMA_VERSION = 1
SENSORS = ("sonar", "left", "right")
SOURCES = ("clicked", "detected")


# Automatic candidates not yet matched to a surveyed target get ids from here up, so they
# never collide with the operator's targets (numbered from 1).
CANDIDATE_TARGET_BASE = 1000

class MarksError(ValueError):
    """A marks file or mark that cannot be used; the message names the file and the mark."""


@dataclass(frozen=True)
class Mark:
    """One target in one frame of one sensor (see the module docstring for units)."""

    target: int
    frame: int
    sensor: str
    position: tuple[float, float]  # sonar: (range_m, azimuth_deg); images: (u, v) px
    source: str = "clicked"
    refined: tuple[float, float] | None = None
    sigma: tuple[float, float] | None = None  # of refined (else of position), same units
    fan_pixel: tuple[float, float] | None = None  # sonar marks clicked on the fan image
    confirmed: bool | None = None  # an operator accepted it (default: clicked marks are)
    score: float | None = None  # detector confidence in [0, 1]
    stamp_ns: int | None = None  # host monotonic receive time of the frame

    def __post_init__(self) -> None:
        if isinstance(self.target, bool) or not isinstance(self.target, int) or self.target < 0:
            raise MarksError(f"target must be a non-negative integer id, got {self.target!r}")
        if isinstance(self.frame, bool) or not isinstance(self.frame, int) or self.frame < 0:
            raise MarksError(f"frame must be a non-negative integer, got {self.frame!r}")
        if self.sensor not in SENSORS:
            raise MarksError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.source not in SOURCES:
            raise MarksError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        for name in ("position", "refined", "sigma", "fan_pixel"):
            value = getattr(self, name)
            if value is None:
                if name == "position":
                    raise MarksError("position is required")
                continue
            try:
                pair = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise MarksError(f"{name} must be two numbers, got {value!r}") from None
            if len(pair) != 2 or not all(math.isfinite(v) for v in pair):
                raise MarksError(f"{name} must be two finite numbers, got {value!r}")
            if name == "sigma" and not all(v > 0 for v in pair):
                raise MarksError(f"sigma must be positive, got {value!r}")
            object.__setattr__(self, name, pair)
        if self.sensor == "sonar" and self.position[0] <= 0:
            raise MarksError(f"a sonar mark needs a positive range, got {self.position[0]} m")
        if self.score is not None:
            object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "confirmed",
                           self.source == "clicked" if self.confirmed is None else bool(self.confirmed))

    # views ------------------------------------------------------------------
    @property
    def best(self) -> tuple[float, float]:
        """The refined position when there is one, else the marked one."""
        return self.refined if self.refined is not None else self.position

    @property
    def key(self) -> tuple[str, int, int]:
        """(sensor, frame, target): at most one mark per key in a set."""
        return (self.sensor, self.frame, self.target)

    @property
    def range_m(self) -> float:
        self._need_sonar()
        return self.best[0]

    @property
    def azimuth_deg(self) -> float:
        self._need_sonar()
        return self.best[1]

    def _need_sonar(self) -> None:
        if self.sensor != "sonar":
            raise MarksError(f"mark {self.key} is an image mark: it has no range or azimuth")

    # persistence ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"target": self.target, "frame": self.frame, "sensor": self.sensor,
                             "source": self.source, "confirmed": self.confirmed}
        if self.sensor == "sonar":
            d["range_m"], d["azimuth_deg"] = self.position
            if self.refined is not None:
                d["refined_range_m"], d["refined_azimuth_deg"] = self.refined
            if self.sigma is not None:
                d["sigma_range_m"], d["sigma_azimuth_deg"] = self.sigma
            if self.fan_pixel is not None:
                d["fan_pixel"] = list(self.fan_pixel)
        else:
            d["pixel"] = list(self.position)
            if self.refined is not None:
                d["refined_pixel"] = list(self.refined)
            if self.sigma is not None:
                d["sigma_px"] = list(self.sigma)
        if self.score is not None:
            d["score"] = self.score
        if self.stamp_ns is not None:
            d["stamp_ns"] = int(self.stamp_ns)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Mark":
        if not isinstance(d, dict):
            raise MarksError(f"a mark must be an object, got {type(d).__name__}")
        for key in ("target", "frame", "sensor"):
            if key not in d:
                raise MarksError(f"missing field {key!r}")
        sensor = d["sensor"]

        def pair(*keys: str) -> tuple[float, float] | None:
            if len(keys) == 1:
                return None if d.get(keys[0]) is None else tuple(d[keys[0]])  # type: ignore[return-value]
            present = [k in d for k in keys]
            if not any(present):
                return None
            if not all(present):
                missing = [k for k, p in zip(keys, present) if not p]
                raise MarksError(f"missing field {missing[0]!r}")
            return (d[keys[0]], d[keys[1]])

        if sensor == "sonar":
            position = pair("range_m", "azimuth_deg")
            if position is None:
                raise MarksError("missing field 'range_m'")
            refined = pair("refined_range_m", "refined_azimuth_deg")
            sigma = pair("sigma_range_m", "sigma_azimuth_deg")
            fan_pixel = pair("fan_pixel")
        else:
            position = pair("pixel")
            if position is None:
                raise MarksError("missing field 'pixel'")
            refined = pair("refined_pixel")
            sigma = pair("sigma_px")
            fan_pixel = None
        target, frame = d["target"], d["frame"]
        if isinstance(target, float) and target.is_integer():
            target = int(target)
        if isinstance(frame, float) and frame.is_integer():
            frame = int(frame)
        return cls(target=target, frame=frame, sensor=sensor, position=position,
                   source=d.get("source", "clicked"), refined=refined, sigma=sigma, fan_pixel=fan_pixel,
                   confirmed=d.get("confirmed"),
                   score=d.get("score"), stamp_ns=d.get("stamp_ns"))


@dataclass(frozen=True)
class SyncPair:
    """A synchronised (stereo frame, sonar ping) pair: the unit a calibration row comes from."""

    stereo_frame: int
    sonar_ping: int
    dt_s: float  # sonar stamp minus stereo stamp
    station: int = -1  # still-station index, -1 when unknown or moving

    def to_dict(self) -> dict[str, Any]:
        return {"stereo_frame": self.stereo_frame, "sonar_ping": self.sonar_ping, "dt_s": self.dt_s,
                "station": self.station}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SyncPair":
        try:
            return cls(int(d["stereo_frame"]), int(d["sonar_ping"]), float(d["dt_s"]), int(d.get("station", -1)))
        except KeyError as exc:
            raise MarksError(f"missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise MarksError(f"bad pair: {exc}") from None


@dataclass
class MarkSet:
    """All marks of a session plus the synchronised pairs they belong to.

    Observers (the GUI) subscribe to changes; one mark per (sensor, frame, target):
    adding a mark with the same key replaces the old one.
    """

    marks: list[Mark] = field(default_factory=list)
    pairs: list[SyncPair] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    _observers: list[Callable[["MarkSet"], None]] = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_key: dict[tuple, Mark] = {}
        for m in self.marks:
            by_key[m.key] = m
        self.marks = list(by_key.values())

    def __len__(self) -> int:
        return len(self.marks)

    def __iter__(self) -> Iterator[Mark]:
        return iter(self.marks)

    # observation ------------------------------------------------------------
    def subscribe(self, callback: Callable[["MarkSet"], None]) -> None:
        self._observers.append(callback)

    def _changed(self) -> None:
        for cb in list(self._observers):
            cb(self)

    # editing ----------------------------------------------------------------
    def add(self, mark: Mark) -> None:
        self.marks = [m for m in self.marks if m.key != mark.key] + [mark]
        self._changed()

    def extend(self, marks: Iterable[Mark]) -> None:
        new = {m.key: m for m in marks}
        self.marks = [m for m in self.marks if m.key not in new] + list(new.values())
        self._changed()

    def remove(self, sensor: str, frame: int, target: int) -> bool:
        before = len(self.marks)
        self.marks = [m for m in self.marks if m.key != (sensor, frame, target)]
        changed = len(self.marks) != before
        if changed:
            self._changed()
        return changed

    def confirm(self, sensor: str, frame: int, target: int, new_target: int | None = None) -> Mark:
        """The operator accepts a detected candidate (optionally under another id)."""
        mark = self.get(sensor, frame, target)
        if mark is None:
            raise MarksError(f"no {sensor} mark of target {target} in frame {frame}")
        confirmed = replace(mark, confirmed=True, target=mark.target if new_target is None else int(new_target))
        self.marks = [m for m in self.marks if m.key not in (mark.key, confirmed.key)] + [confirmed]
        self._changed()
        return confirmed

    # queries ----------------------------------------------------------------
    def get(self, sensor: str, frame: int, target: int) -> Mark | None:
        for m in self.marks:
            if m.key == (sensor, frame, target):
                return m
        return None

    def select(self, sensor: str | None = None, frame: int | None = None, target: int | None = None,
               source: str | None = None, confirmed: bool | None = None) -> list[Mark]:
        return [m for m in self.marks
                if (sensor is None or m.sensor == sensor) and (frame is None or m.frame == frame)
                and (target is None or m.target == target) and (source is None or m.source == source)
                and (confirmed is None or m.confirmed == confirmed)]

    def targets(self) -> list[int]:
        return sorted({m.target for m in self.marks})

    # persistence ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        order = {s: i for i, s in enumerate(SENSORS)}
        marks = sorted(self.marks, key=lambda m: (order[m.sensor], m.frame, m.target))
        return {"schema_version": MARKS_SCHEMA_VERSION,
                "units": {"sonar": "range_m, azimuth_deg (positive towards sonar +X)",
                          "left/right": "pixel (u, v), OpenCV convention (pixel centres at integers)"},
                "meta": self.meta, "pairs": [p.to_dict() for p in self.pairs],
                "marks": [m.to_dict() for m in marks]}

    @classmethod
    def from_dict(cls, data: Any, where: str = "marks") -> "MarkSet":
        if not isinstance(data, dict):
            raise MarksError(f"{where}: expected a JSON object")
        version = data.get("schema_version")
        if not isinstance(version, int) or version > MARKS_SCHEMA_VERSION:
            raise MarksError(f"{where}: schema_version {version!r} is not readable by this software "
                             f"(reads up to {MARKS_SCHEMA_VERSION})")
        raw_marks = data.get("marks", [])
        if not isinstance(raw_marks, list):
            raise MarksError(f"{where}: 'marks' must be a list")
        marks, seen = [], set()
        for i, d in enumerate(raw_marks):
            try:
                m = Mark.from_dict(d)
            except MarksError as exc:
                raise MarksError(f"{where}: marks[{i}]: {exc}") from None
            if m.key in seen:
                raise MarksError(f"{where}: marks[{i}]: duplicate {m.sensor} mark of target {m.target} "
                                 f"in frame {m.frame}")
            seen.add(m.key)
            marks.append(m)
        pairs = []
        for i, d in enumerate(data.get("pairs", []) or []):
            try:
                pairs.append(SyncPair.from_dict(d))
            except MarksError as exc:
                raise MarksError(f"{where}: pairs[{i}]: {exc}") from None
        return cls(marks=marks, pairs=pairs, meta=dict(data.get("meta") or {}))

    def save(self, path: str | Path) -> None:
        """Write atomically (.part then rename)."""
        write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "MarkSet":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise MarksError(f"{path}: cannot read: {exc.strerror or exc}") from None
        except ValueError as exc:
            raise MarksError(f"{path}: not valid JSON: {exc}") from None
        return cls.from_dict(data, where=str(path))

    @classmethod
    def load_or_empty(cls, path: str | Path) -> "MarkSet":
        return cls.load(path) if Path(path).is_file() else cls()
