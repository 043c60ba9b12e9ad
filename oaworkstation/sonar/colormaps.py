"""Colour maps for sonar images: 256-entry RGB lookup tables (uint8, shape (256, 3)).

Perceptual maps come from OpenCV's tables (a well-kept source), "gray" is the
identity and "oculus" is an amber palette close to what sonar operators know.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from oaworkstation.settings.schema import SettingsError

_CV_MAPS = {
    "viridis": cv2.COLORMAP_VIRIDIS,
    "inferno": cv2.COLORMAP_INFERNO,
    "magma": cv2.COLORMAP_MAGMA,
    "plasma": cv2.COLORMAP_PLASMA,
    "jet": cv2.COLORMAP_JET,
    "bone": cv2.COLORMAP_BONE,
    "hot": cv2.COLORMAP_HOT,
    "ocean": cv2.COLORMAP_OCEAN,
}

# (position, R, G, B) anchors of the amber sonar palette
_OCULUS_ANCHORS = ((0.0, 0, 0, 0), (0.25, 10, 30, 70), (0.55, 170, 95, 10), (0.8, 250, 200, 60),
                   (1.0, 255, 255, 230))

COLORMAPS = ("gray", "oculus", *_CV_MAPS)


@lru_cache(maxsize=None)
def colormap(name: str) -> np.ndarray:
    """The (256, 3) uint8 RGB table of a named colour map (read-only)."""
    if name == "gray":
        lut = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1)
    elif name == "oculus":
        pos = np.array([a[0] for a in _OCULUS_ANCHORS])
        x = np.linspace(0.0, 1.0, 256)
        lut = np.stack([np.interp(x, pos, [a[c] for a in _OCULUS_ANCHORS]) for c in (1, 2, 3)], axis=1)
        lut = np.rint(lut).astype(np.uint8)
    elif name in _CV_MAPS:
        bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1), _CV_MAPS[name])
        lut = np.ascontiguousarray(bgr.reshape(256, 3)[:, ::-1])
    else:
        raise ValueError(f"unknown colour map {name!r}; choose one of {', '.join(COLORMAPS)}")
    lut.setflags(write=False)
    return lut


def apply_colormap(gray: np.ndarray, name_or_lut: str | np.ndarray = "oculus") -> np.ndarray:
    """uint8 (H, W) -> RGB uint8 (H, W, 3) through a colour map."""
    lut = colormap(name_or_lut) if isinstance(name_or_lut, str) else np.asarray(name_or_lut, np.uint8)
    if lut.shape != (256, 3):
        raise ValueError(f"a colour map must be a (256, 3) table, got {lut.shape}")
    g = np.asarray(gray)
    if g.dtype != np.uint8:
        raise ValueError(f"apply_colormap needs uint8 input, got {g.dtype}")
    # three single-channel lookups and a merge: faster than a 3-channel LUT on a merged image
    return cv2.merge([cv2.LUT(g, _channel(lut, c)) for c in range(3)])


def _channel(lut: np.ndarray, c: int) -> np.ndarray:
    return np.ascontiguousarray(lut[:, c])


def sonar_lut(name: str, gain: float = 1.0, contrast: float = 1.0) -> np.ndarray:
    """A (256, 3) uint8 RGB table: display value = cmap((gain * v) ** contrast), v in [0, 1].

    Gain and contrast fold into the table, so redrawing a ping costs one table
    look-up per pixel whatever the settings. Base tables: the sonar package's
    colour maps (oaworkstation.sonar.colormaps), plus "copper".
    """
    v = np.linspace(0.0, 1.0, 256)
    v = np.clip(gain * v, 0.0, 1.0) ** contrast
    if name == "copper":
        rgb = np.stack([np.clip(1.25 * v, 0, 1), 0.7812 * v, 0.4975 * v], axis=1)
        return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    try:
        base = colormap(name)
    except ValueError:
        raise SettingsError(f"display.sonar_colormap: unknown colour map {name!r}") from None
    return np.ascontiguousarray(base[np.round(v * 255).astype(int)])
