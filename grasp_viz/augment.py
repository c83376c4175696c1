"""FCGN's online augmentation (Zhou et al., IROS 2018, Sec. V-A) and the test-time crop.

All geometry is one 2x3 affine matrix ``M`` from source pixels to crop (network) pixels.
The image is resampled once with it and the GT corners are moved by the same matrix, so
image and labels cannot drift apart::

    M = T(crop centre + shift) . F(flip_x, flip_y) . R(angle) . S(scale) . T(-image centre)

Conventions (those of ``geometry.py``): integer coordinates are pixel centres, as in
OpenCV. A W x H image has its centre at ``((W-1)/2, (H-1)/2)``, a flip maps x -> W-1-x,
and an ``out`` x ``out`` crop holds the pixel centres 0 .. out-1 (its edges are at -0.5
and out-0.5). A positive ``angle`` turns the image counter-clockwise *on screen*, the way
theta counts, so a grasp with theta = 0 has theta = +angle afterwards. ``scale`` is crop
pixels per source pixel: 1 for the 640x480 Cornell images, 1/0.7 for the 224x224 crops
(made at scale 0.7), so objects have the same size in pixels in both.

Drop rule: a GT is kept iff its centre lies in ``[0, out)`` on both axes of the crop. The
matcher gives a GT to the grid cell that holds its centre, so a GT centred outside cannot
be matched; one that is only partly outside still teaches the network the rectangle. (The
co-author's code dropped every GT with a corner outside the crop, which throws away many
border grasps; see docs/fcgn-reference.md, section 5.)
"""

from __future__ import annotations

import cv2
import numpy as np

from grasp_viz.geometry import corners_to_grasps, grasps_to_corners, normalize_angle

OUT_SIZE = 320  # the paper's network input, 320 x 320
MAX_SHIFT = 50.0  # px on each axis (Sec. V-A)
MAX_ANGLE = 15.0  # degrees (Sec. V-A)

# Photometric jitter: each factor is drawn uniformly from its range; 1 leaves the image as it is.
BRIGHTNESS = (0.75, 1.25)  # scale all channels: lamp and exposure differ between sessions
CONTRAST = (0.75, 1.25)  # blend with the mean grey: the camera's gain and the lighting vary
SATURATION = (0.7, 1.3)  # blend with each pixel's grey: objects of one shape come in many colours
SHARPNESS = (0.5, 1.5)  # blend with a 3x3 blur: < 1 blurs (focus), > 1 sharpens, like PIL's Sharpness


def crop_transform(image_size, out_size=OUT_SIZE, scale=1.0, shift=(0.0, 0.0), angle=0.0,
                   flip_x=False, flip_y=False) -> np.ndarray:
    """The affine map from source pixels to the pixels of an ``out_size`` square crop.

    The source image is scaled and turned about its centre, mirrored, and the crop is the
    window centred on the image centre moved by ``shift``.

    Args:
        image_size: ``(height, width)`` of the source, i.e. ``image.shape[:2]``.
        shift: ``(dx, dy)`` in crop pixels; the image content moves by it (right, down).
        angle: degrees, counter-clockwise on screen positive.
        flip_x / flip_y: mirror left-right / top-bottom (applied after the rotation).
    Returns:
        ``(2, 3)`` float64 ``M``, ``crop_xy = M[:, :2] @ source_xy + M[:, 2]``.
    """
    height, width = image_size
    a = np.deg2rad(angle)
    # y points down, so this matrix turns a vector counter-clockwise *on screen*
    # (the same as cv2.getRotationMatrix2D with a positive angle).
    rotation = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    mirror = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0])
    linear = mirror @ rotation * scale  # (2, 2)
    centre_in = np.array([(width - 1) / 2, (height - 1) / 2])
    centre_out = np.full(2, (out_size - 1) / 2) + np.asarray(shift, dtype=np.float64)
    return np.hstack([linear, (centre_out - linear @ centre_in)[:, None]])


def center_transform(image_size, out_size=OUT_SIZE, scale=1.0) -> np.ndarray:
    """The deterministic test-time crop: the window centred on the image centre.

    For a 640x480 image at scale 1 that is x in [160, 480), y in [80, 400) of the source.
    It does not depend on the GTs (a crop centred on them would leak their position).
    """
    return crop_transform(image_size, out_size, scale)


def random_transform(rng: np.random.Generator, image_size, out_size=OUT_SIZE, scale=1.0,
                     max_shift=MAX_SHIFT, max_angle=MAX_ANGLE, flip=True) -> np.ndarray:
    """A random crop transform: shift ~ U[-max_shift, max_shift] px on each axis, angle ~
    U[-max_angle, max_angle] degrees, and (if ``flip``) each flip with probability 0.5."""
    shift = rng.uniform(-max_shift, max_shift, size=2)
    angle = rng.uniform(-max_angle, max_angle)
    flip_x, flip_y = rng.random(2) < 0.5 if flip else (False, False)
    return crop_transform(image_size, out_size, scale, shift, angle, flip_x, flip_y)


def invert(matrix: np.ndarray) -> np.ndarray:
    """The inverse map, crop pixels -> source pixels, ``(2, 3)``. At test time
    ``warp_grasps(predictions, invert(M))`` puts predictions back on the original image."""
    return cv2.invertAffineTransform(matrix)


def warp_image(image: np.ndarray, matrix: np.ndarray, out_size=OUT_SIZE) -> np.ndarray:
    """Resample ``image (H, W, 3) uint8`` into the ``(out_size, out_size, 3) uint8`` crop."""
    # BORDER_REPLICATE: the table goes on past the frame, so a rotated or shifted window
    # shows more of it instead of black wedges, which the test images never have.
    return cv2.warpAffine(image, matrix, (out_size, out_size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def warp_grasps(grasps, matrix: np.ndarray) -> np.ndarray:
    """Move grasps ``(N, 5)`` by ``matrix``: transform their 4 corners and project back.

    Exact for similarity transforms (rotation, flips, uniform scale, translation): the
    centre moves, w and h scale, theta turns with the rotation and flips mirror it.
    Returns ``(N, 5)`` float64.
    """
    grasps = np.asarray(grasps, dtype=np.float64).reshape(-1, 5)
    if np.array_equal(matrix[:, :2], np.eye(2)):  # a translation (the centre crop) moves centres only
        moved = np.abs(grasps)
        moved[:, :2], moved[:, 4] = grasps[:, :2] + matrix[:, 2], normalize_angle(grasps[:, 4])
        return moved
    moved = grasps_to_corners(grasps) @ matrix[:, :2].T + matrix[:, 2]  # (N, 4, 2)
    return corners_to_grasps(moved)


def in_window(grasps: np.ndarray, out_size=OUT_SIZE) -> np.ndarray:
    """The drop rule: ``(N,)`` bool, True where the centre lies in ``[0, out_size)^2``."""
    x, y = grasps[:, 0], grasps[:, 1]
    return (x >= 0) & (x < out_size) & (y >= 0) & (y < out_size)


def jitter_colour(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random sharpness, brightness, saturation and contrast of a uint8 ``(H, W, 3)`` image.

    Grey is the plain mean of the channels, so the result does not depend on RGB vs BGR.
    """
    sharp, bright, sat, contrast = (rng.uniform(*r) for r in (SHARPNESS, BRIGHTNESS, SATURATION, CONTRAST))
    blurred = cv2.GaussianBlur(image, (3, 3), 0)
    x = cv2.addWeighted(image, sharp, blurred, 1 - sharp, 0)  # factor 0 = blurred, 1 = image
    # Brightness, saturation and contrast are linear in each pixel's colour, so they fold
    # into one 3x4 matrix that cv2.transform applies (rounding and clipping to uint8) in
    # one pass; numpy broadcasting over (H, W, 3) is some 25 times slower.
    grey = np.full((3, 3), 1 / 3)  # a pixel's grey, broadcast to its 3 channels
    colour = bright * (sat * np.eye(3) + (1 - sat) * grey)  # brightness, then saturation
    mean = bright * np.mean(cv2.mean(x)[:3])  # mean grey after them (saturation keeps grey)
    return cv2.transform(x, np.hstack([contrast * colour, np.full((3, 1), (1 - contrast) * mean)]))


def augment(image: np.ndarray, grasps, rng: np.random.Generator, scale=1.0, out_size=OUT_SIZE,
            max_shift=MAX_SHIFT, max_angle=MAX_ANGLE):
    """One training sample: random crop transform, drop rule, colour jitter.

    Args:
        image: ``(H, W, 3)`` uint8.
        grasps: ``(N, 5)`` GTs in source pixels.
        scale: crop pixels per source pixel (1 for Cornell, 1/0.7 for the 224 crops).
        max_shift / max_angle: the ranges of ``random_transform`` (the paper's by default).
    Returns:
        ``image (out, out, 3) uint8``, ``grasps (M, 5)`` in crop pixels and ``kept (N,)``
        bool, which of the input GTs survived the drop rule (in order).
    """
    grasps = _check(image, grasps)
    matrix = random_transform(rng, image.shape[:2], out_size, scale, max_shift, max_angle)
    moved = warp_grasps(grasps, matrix)
    kept = in_window(moved, out_size)
    return jitter_colour(warp_image(image, matrix, out_size), rng), moved[kept], kept


def center_crop(image: np.ndarray, grasps, scale=1.0, out_size=OUT_SIZE):
    """The evaluation crop (no jitter): ``(image, grasps (M, 5), kept (N,), matrix)``.

    Score predictions on the original image: map them back with ``invert(matrix)`` and
    compare them with all of the image's GTs, not only the kept ones.
    """
    grasps = _check(image, grasps)
    matrix = center_transform(image.shape[:2], out_size, scale)
    moved = warp_grasps(grasps, matrix)
    kept = in_window(moved, out_size)
    return warp_image(image, matrix, out_size), moved[kept], kept, matrix


def _check(image, grasps) -> np.ndarray:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    grasps = np.asarray(grasps, dtype=np.float64)
    if grasps.ndim != 2 or grasps.shape[1] != 5:
        raise ValueError(f"grasps must be (N, 5) as (x, y, w, h, theta), got {grasps.shape}")
    return grasps
