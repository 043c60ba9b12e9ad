"""Records that cross package lines: one stereo frame and the camera errors.

A :class:`StereoFrame` is what every camera backend returns and what the
session reader gives back: both eyes as BGR uint8, the host receive stamp and
the metadata dict that is stored as the EXIF UserComment JSON of its JPEGs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oaworkstation.timebase import Stamp


class CameraError(RuntimeError):
    """A camera that cannot be opened, configured or read; the message says which and why."""


class EndOfStream(CameraError):
    """A finite source (video file, recorded session) has no more frames."""


@dataclass
class StereoFrame:
    """One synchronised left/right pair (the ZED2's eyes are hardware-synchronised)."""

    index: int
    left: np.ndarray
    right: np.ndarray
    stamp: Stamp
    metadata: dict = field(default_factory=dict)

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.left.shape[:2]
        return int(w), int(h)

    def validate(self) -> "StereoFrame":
        """Check the images a backend produced; raises ValueError saying what is wrong."""
        for eye, img in (("left", self.left), ("right", self.right)):
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"frame {self.index}: {eye} image must be HxWx3 uint8 BGR, got "
                                 f"{getattr(img, 'shape', None)} {getattr(img, 'dtype', type(img).__name__)}")
        if self.left.shape != self.right.shape:
            raise ValueError(f"frame {self.index}: left {self.left.shape} and right {self.right.shape} differ")
        return self
