"""Geometry backplanes of real frames that have none: ray casting a shape model from the label pose.

A product without per-pixel geometry (TAGCAMS, NAVCAM, most MSI products) still gets real
correspondences when its pose is known: :func:`backplanes_from_shape` casts one ray per pixel centre
with the renderer's ray caster (:class:`astrofeat.world.render.Renderer`) and keeps the body-fixed
surface point, depth and face of each pixel. The shadow mask of sec. IV-B comes from the image
itself (:func:`shadow_mask`): threshold, then erode-dilate-erode, which removes stars and small
specks and fills small shadows, so only large shadowed regions are excluded from correspondences.

:func:`lit_silhouette_iou` is the check that a pose puts the body where the image shows it: the
IoU of the image's lit-pixel mask and the ray-cast silhouette of the lit body.
"""
from __future__ import annotations

import numpy as np

from astrofeat.geometry import Camera, Pose


def _odd(n: float) -> int:
    n = max(1, int(round(n)))
    return n if n % 2 else n + 1


def lit_mask(image: np.ndarray, fraction: float = 0.1, p_bg: float = 4.0, p_hi: float = 99.9) -> np.ndarray:
    """``(H, W)`` bool: pixels brighter than ``v_bg + fraction (v_hi - v_bg)`` (percentiles ``p_bg``,
    ``p_hi`` of the finite pixels); NaN pixels are not lit."""
    v = np.asarray(image, np.float64)
    ok = np.isfinite(v)
    if not ok.any():
        return np.zeros(v.shape, bool)
    v_bg, v_hi = np.percentile(v[ok], [p_bg, p_hi])
    with np.errstate(invalid="ignore"):
        return ok & (v > v_bg + fraction * (v_hi - v_bg))


def shadow_mask(image: np.ndarray, surface: np.ndarray | None = None, fraction: float = 0.1,
                kernel_px: float | None = None) -> np.ndarray:
    """Large shadows of sec. IV-B: ``(H, W)`` bool, True where a pixel (of the body, if ``surface``
    ``(H, W)`` bool is given) lies in a large shadowed region.

    The lit mask (:func:`lit_mask`) is eroded (stars and specks vanish), dilated twice as much (small
    shadows close), and eroded again (the lit boundary returns); the shadow mask is its complement.
    ``kernel_px`` (odd, default 1 % of the shorter side, at least 3) sets the smallest shadow kept.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"shadow_mask: expected an (H, W) image, got shape {img.shape}")
    k = _odd(kernel_px if kernel_px is not None else max(3.0, 0.01 * min(img.shape)))
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    se2 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k - 1, 2 * k - 1))
    lit = lit_mask(img, fraction).astype(np.uint8)
    lit = cv2.erode(lit, se)
    lit = cv2.dilate(lit, se2)
    lit = cv2.erode(lit, se)
    shadow = lit == 0
    if surface is not None:
        surface = np.asarray(surface, bool)
        if surface.shape != img.shape:
            raise ValueError(f"shadow_mask: surface mask {surface.shape} does not match image {img.shape}")
        shadow &= surface
    return shadow


def surface_function(renderer):
    """``surface(direction) -> point`` on the shape model (metres) for PDS3 latitude/longitude
    positions: the outermost hit of a ray from outside the body towards its centre (None on a miss)."""

    def surface(d: np.ndarray) -> np.ndarray | None:
        d = np.asarray(d, np.float64)
        d = d / np.linalg.norm(d)
        origin = 2.0 * renderer.radius * d
        face, t, _, _ = renderer.cast(origin[None], -d[None])
        if face[0] < 0:
            return None
        return origin - t[0] * d

    return surface


def backplanes_from_shape(renderer, camera: Camera, pose: Pose, sun: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-pixel geometry of a pinhole frame from a shape model.

    Args:
        renderer: :class:`astrofeat.world.render.Renderer` of the body (mesh in metres, body frame).
        camera, pose: the frame's pinhole intrinsics and pose (undistort the image first).
        sun: unit vector to the Sun (body frame) for the geometric shadow; none if None.

    Returns:
        ``xyz (H, W, 3)`` float64 metres (NaN off the body), ``depth (H, W)`` float32 metres,
        ``face (H, W)`` int32 (-1 off the body), ``model_shadow (H, W)`` bool (cast shadow or facing
        away from the Sun under ``sun``; all False without it).
    """
    if sun is not None:
        frame = renderer.render(camera, pose, sun)
        return {"xyz": frame.xyz, "depth": frame.depth, "face": frame.face, "model_shadow": frame.shadow}
    d_cam = camera.pixel_rays().reshape(-1, 3)
    d_body = d_cam @ pose.R
    centre = np.asarray(pose.position, np.float64)
    face, t, _, _ = renderer.cast(centre, d_body)
    H, W = camera.height, camera.width
    xyz = np.full((H * W, 3), np.nan)
    depth = np.full(H * W, np.nan, np.float32)
    hit = face >= 0
    xyz[hit] = centre + t[hit, None] * d_body[hit]
    depth[hit] = t[hit] * d_cam[hit, 2]
    return {"xyz": xyz.reshape(H, W, 3), "depth": depth.reshape(H, W), "face": face.astype(np.int32).reshape(H, W),
            "model_shadow": np.zeros((H, W), bool)}


def lit_silhouette_iou(image: np.ndarray, face: np.ndarray, model_shadow: np.ndarray | None = None,
                       fraction: float = 0.1) -> dict[str, float]:
    """Agreement of an image with a ray-cast of its pose.

    Returns ``iou_lit``: IoU of the image's lit mask (:func:`lit_mask`) and the ray-cast lit body
    (``face >= 0`` and not ``model_shadow``); ``iou_silhouette``: IoU of the lit mask and the whole
    ray-cast silhouette; ``image_lit`` / ``model_lit`` / ``model_body``: the masks' pixel fractions.
    """
    lit = lit_mask(image, fraction)
    body = np.asarray(face) >= 0
    model = body & ~np.asarray(model_shadow, bool) if model_shadow is not None else body

    def iou(a, b):
        u = (a | b).sum()
        return float((a & b).sum() / u) if u else 1.0

    return {"iou_lit": iou(lit, model), "iou_silhouette": iou(lit, body), "image_lit": float(lit.mean()),
            "model_lit": float(model.mean()), "model_body": float(body.mean())}


def best_shift_px(image_mask: np.ndarray, model_mask: np.ndarray, max_shift: int = 40) -> tuple[int, int, float]:
    """The integer shift ``(dx, dy)`` of the model mask that maximises its IoU with the image mask
    (search within ``max_shift`` px, coarse-to-fine), and that IoU: the pose error seen in the image."""
    a = np.asarray(image_mask, bool)
    b = np.asarray(model_mask, bool)

    def iou_at(dx, dy):
        sh = np.zeros_like(b)
        H, W = b.shape
        ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
        xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
        sh[yd, xd] = b[ys, xs]
        u = (a | sh).sum()
        return float((a & sh).sum() / u) if u else 0.0

    best = (0, 0, iou_at(0, 0))
    step = max(1, max_shift // 8)
    cx, cy = 0, 0
    while True:
        for dy in range(cy - 4 * step, cy + 4 * step + 1, step):
            for dx in range(cx - 4 * step, cx + 4 * step + 1, step):
                if abs(dx) <= max_shift and abs(dy) <= max_shift:
                    v = iou_at(dx, dy)
                    if v > best[2]:
                        best = (dx, dy, v)
        cx, cy = best[0], best[1]
        if step == 1:
            return best
        step = max(1, step // 2)
