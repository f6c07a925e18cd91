"""Pinhole camera presets of real small-body instruments (sec. IV-C uses TAGCAMS), scaled to any size.

Each preset holds the native detector from its public instrument kernel; :meth:`Instrument.camera`
crops the detector centrally to the requested aspect ratio and rescales it, so pixels stay square
and the angular pixel scale changes only by the resize factor. Lens distortion is not modelled: the
renderer is an ideal pinhole with the instrument's focal length and field of view.

Values are copied here (not read from the kernels at run time):

- TAGCAMS NavCam (OSIRIS-REx, NAIF ID -64081): ``orex_tagcams_addendum_v06.ti`` (ISIS3 test data):
  ``INS-64081_FOCAL_LENGTH = 0.00764`` (7.64 mm), ``PIXEL_SIZE = 2.2`` (um, ``TRANSX`` 0.0022 mm/px),
  ``BORESIGHT = (1269.083, 950.747)`` (OpenCV 0-based optical centre); detector 2592 x 1944 from the
  NavCam ISIS label ``20200303T213031S138_ncm_L0.pvl``. 7.64 / 0.0022 = 3472.7 px agrees with the
  kernel's ``OPENCV_OD_F = 3473.26`` to 0.02 %.
- NEAR MSI (NAIF ID -93001): ``msiAddendum002.ti``: ``FOCAL_LENGTH = 166.85`` mm, ``PIXEL_PITCH =
  0.016`` mm (10428.125 px), boresight sample 269.0, line 206.5 (ISIS, 1-based) on the 537 x 412
  resampled frame.
- Hayabusa AMICA (NAIF ID -130102): ``amica31.ti``: ``FOCAL_LENGTH = 0.1208`` m, ``PIXEL_SIZE =
  0.000012`` m (10066.7 px), ``PIXEL_SAMPLES = PIXEL_LINES = 1024``, ``CENTER = (511.5, 511.5)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from astrofeat.geometry import Camera


@dataclass(frozen=True)
class Instrument:
    """A detector: ``width x height`` pixels, focal length and pixel pitch in mm, optical centre
    ``(cx, cy)`` in 0-based pixel-centre coordinates."""

    name: str
    width: int
    height: int
    focal_length_mm: float
    pixel_pitch_mm: float
    cx: float
    cy: float

    @property
    def focal_px(self) -> float:
        return self.focal_length_mm / self.pixel_pitch_mm

    @property
    def native(self) -> Camera:
        return Camera(self.width, self.height, self.focal_px, self.focal_px, self.cx, self.cy)

    def fov_deg(self) -> tuple[float, float]:
        """Full field of view ``(x, y)`` in degrees of the native detector."""
        f = self.focal_px
        return (float(np.degrees(2 * np.arctan(self.width / 2 / f))),
                float(np.degrees(2 * np.arctan(self.height / 2 / f))))

    def camera(self, width: int, height: int | None = None) -> Camera:
        """The instrument imaged onto a ``width x height`` output (``height`` defaults to ``width``).

        The detector is cropped centrally to the output aspect ratio, then resized: pixels stay
        square and the optical centre keeps its offset from the detector centre, scaled.
        """
        height = width if height is None else height
        _check_size(width, height)
        crop_w, crop_h = float(self.width), float(self.height)
        if width / height > self.width / self.height:
            crop_h = self.width * height / width
        else:
            crop_w = self.height * width / height
        s = width / crop_w
        # crop window centred on the detector: optical centre shifts by half the removed margin
        cx = self.cx - (self.width - crop_w) / 2
        cy = self.cy - (self.height - crop_h) / 2
        f = self.focal_px * s
        return Camera(int(width), int(height), f, f, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5)


TAGCAMS_NAVCAM = Instrument("tagcams-navcam", 2592, 1944, 7.64, 0.0022, 1269.083, 950.747)
NEAR_MSI = Instrument("near-msi", 537, 412, 166.85, 0.016, 268.0, 205.5)
HAYABUSA_AMICA = Instrument("hayabusa-amica", 1024, 1024, 120.8, 0.012, 511.5, 511.5)

INSTRUMENTS: dict[str, Instrument] = {i.name: i for i in (TAGCAMS_NAVCAM, NEAR_MSI, HAYABUSA_AMICA)}


def _check_size(width: int, height: int) -> None:
    if int(width) != width or int(height) != height or width < 8 or height < 8:
        raise ValueError(f"camera output size must be integers >= 8, got {width}x{height}")


def generic_camera(width: int, height: int | None = None, fov_deg: float = 30.0) -> Camera:
    """Ideal pinhole with horizontal field of view ``fov_deg`` and the principal point at the centre."""
    height = width if height is None else height
    _check_size(width, height)
    if not 0.1 <= fov_deg < 170:
        raise ValueError(f"generic camera: fov_deg must be in [0.1, 170), got {fov_deg}")
    return Camera.from_fov(int(width), int(height), fov_deg)


def make_camera(name: str, width: int, height: int | None = None) -> Camera:
    """Camera by name: an instrument preset (``tagcams-navcam``, ``near-msi``, ``hayabusa-amica``) or
    ``generic`` / ``generic:<fov_deg>`` (default 30 deg), at ``width x height`` pixels."""
    if name in INSTRUMENTS:
        return INSTRUMENTS[name].camera(width, height)
    if name == "generic" or name.startswith("generic:"):
        fov = 30.0
        if ":" in name:
            try:
                fov = float(name.split(":", 1)[1])
            except ValueError:
                raise ValueError(f"camera {name!r}: expected generic:<fov in degrees>") from None
        return generic_camera(width, height, fov)
    raise ValueError(f"unknown camera {name!r}; choose one of {sorted(INSTRUMENTS)} or generic[:fov_deg]")
