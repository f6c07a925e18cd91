"""Nominal detector models of the instruments whose PDS3/PDS4 products carry no camera model.

ISIS cubes and ISDs carry their own intrinsics; PDS3 and PDS4 labels usually do not, so their
readers look the instrument up here by ``(INSTRUMENT_HOST, INSTRUMENT_ID)`` words. Values and their
sources (copied, not read at run time):

- NEAR MSI: ``msiAddendum002.ti``: 166.85 mm, 0.016 mm pixels (10428.125 px) on the 537 x 412
  resampled frame; raw EDR/IOF frames have 244 lines of 0.027 mm (the same field, so ``fy`` scales
  with the line count).
- Hayabusa AMICA: ``amica31.ti``: 120.8 mm, 0.012 mm pixels, 1024 x 1024, centre (511.5, 511.5).
- OSIRIS-REx TAGCAMS NavCam: ``orex_tagcams_addendum_v06.ti`` (via :mod:`astrofeat.world.camera`).
- Dawn FC2: ``dawn_fc_v10.ti``: 150.07 mm, 14 um pixels (focal2pixel 71.408 px/mm), 1024 x 1024.
- Rosetta OSIRIS NAC / WAC: Keller et al. 2007 (Space Sci. Rev. 128): 717.4 mm and 140 mm focal
  lengths, 13.5 um pixels, 2048 x 2048.
- Rosetta NAVCAM: 1024 x 1024, 5.0 deg field (ESA NAVCAM EAICD); focal length from the field.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from astrofeat.geometry import Camera


@dataclass(frozen=True)
class Detector:
    """A detector's native model: ``width x height`` pixels, focal length in pixels along samples
    and along lines, principal point (0-based)."""

    name: str
    words: tuple[str, ...]  # label words that identify it (all must occur in host + instrument id)
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def camera(self, width: int, height: int) -> Camera:
        """The detector read out at ``width x height``: each axis scaled by its own ratio (binned,
        summed or resampled frames keep the full field)."""
        sx, sy = width / self.width, height / self.height
        return Camera(int(width), int(height), self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                      (self.cy + 0.5) * sy - 0.5)


def _from_fov(width: int, fov_deg: float) -> float:
    return (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)


DETECTORS: tuple[Detector, ...] = (
    Detector("near-msi", ("NEAR", "MSI"), 537, 412, 10428.125, 10428.125, 268.0, 205.5),
    Detector("hayabusa-amica", ("HAYABUSA", "AMICA"), 1024, 1024, 120.8 / 0.012, 120.8 / 0.012, 511.5, 511.5),
    Detector("tagcams-navcam", ("OSIRIS", "NAVCAM"), 2592, 1944, 3473.26, 3473.321, 1269.083, 950.747),
    Detector("dawn-fc2", ("DAWN", "FC2"), 1024, 1024, 150.07 * 71.40816909, 150.07 * 71.40816909, 511.5, 511.5),
    Detector("rosetta-osiris-nac", ("ROSETTA", "OSINAC"), 2048, 2048, 717.4 / 0.0135, 717.4 / 0.0135, 1023.5, 1023.5),
    Detector("rosetta-osiris-wac", ("ROSETTA", "OSIWAC"), 2048, 2048, 140.0 / 0.0135, 140.0 / 0.0135, 1023.5, 1023.5),
    Detector("rosetta-navcam", ("ROSETTA", "NAVCAM"), 1024, 1024, _from_fov(1024, 5.0), _from_fov(1024, 5.0), 511.5, 511.5),
)


def find_detector(host: str, instrument: str) -> Detector | None:
    """The detector whose words all occur in ``host + ' ' + instrument`` (case-insensitive, spaces and
    dashes ignored), or None."""
    text = f"{host} {instrument}".upper().replace("-", "").replace("_", " ")
    squashed = text.replace(" ", "")
    for det in DETECTORS:
        if all(w.replace("-", "") in squashed for w in det.words):
            return det
    return None
