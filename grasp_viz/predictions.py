"""Predictions of any detector, in the JSON that ``grasp-viz predict`` writes.

``grasp-viz serve --predictions FILE`` and ``eval --predictions FILE`` show and score them
like the embedded model's: GR-ConvNet, GG-CNN or a rotated-box detector only has to write
this file. Its schema is ``predictions.schema.json`` beside this module::

    {"images": [{"image": "pcd0100r.png",                 # the image's file name
                 "grasps": [{"x": 312.4, "y": 248.0, "w": 41.2, "h": 19.8, "theta": -31.5,
                             "score": 0.93,
                             "corners": [[x0, y0], [x1, y1], [x2, y2], [x3, y3]]},  # optional
                            ...]}]}

Grasps are in the image's own pixels and in ``geometry``'s convention (theta in degrees,
counter-clockwise on screen, w the opening); ``score`` is in [0, 1] (the tool's thresholds
and histogram are), best first or not. ``corners``, when given, must be the rectangle of
``(x, y, w, h, theta)`` (its p0 on either jaw end) within ``CORNER_TOLERANCE`` px: a file
whose corners disagree was written in another convention, and is refused rather than shown
wrong. Every problem is one ``PredictionsError`` naming the file, the image and the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grasp_viz.geometry import grasps_to_corners

SCHEMA = Path(__file__).with_name("predictions.schema.json")
FIELDS = ("x", "y", "w", "h", "theta", "score")
CORNER_TOLERANCE = 1.0  # px: the files' rounding, far below a convention error


class PredictionsError(ValueError):
    """A problem in a predictions file: ``"<path>: image <name>, grasp <i>: <field> ..."``."""


@dataclass(frozen=True)
class Predictions:
    """One image's predicted grasps, as the file gives them."""

    grasps: np.ndarray  # (N, 5) image pixels
    scores: np.ndarray  # (N,)


def load_predictions(path) -> dict[str, Predictions]:
    """Image file name -> its predictions, every field checked (see the module docstring)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, RecursionError, ValueError) as error:
        raise PredictionsError(f"{path}: not a predictions JSON file ({error})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise PredictionsError(f"{path}: expected an object with a list 'images'")
    out = {}
    for i, image in enumerate(data["images"]):
        where = f"{path}: images[{i}]"
        if not isinstance(image, dict) or not isinstance(image.get("image"), str) or not image["image"]:
            raise PredictionsError(f"{where}: 'image' (the image's file name) is missing")
        name = Path(image["image"]).name
        where = f"{path}: image {name}"
        if name in out:
            raise PredictionsError(f"{where}: listed twice")
        if not isinstance(image.get("grasps"), list):
            raise PredictionsError(f"{where}: 'grasps' must be a list")
        rows = [_grasp(g, f"{where}, grasp {j}") for j, g in enumerate(image["grasps"])]
        values = np.array(rows, float).reshape(-1, 6)
        out[name] = Predictions(values[:, :5], values[:, 5])
    return out


def _grasp(grasp, where: str) -> list[float]:
    """One grasp's six numbers, checked; its corners against them when given."""
    if not isinstance(grasp, dict):
        raise PredictionsError(f"{where}: expected an object with {', '.join(FIELDS)}")
    values = []
    for field in FIELDS:
        value = grasp.get(field)
        if type(value) not in (int, float) or not math.isfinite(value):
            raise PredictionsError(f"{where}: '{field}' must be a finite number, got {value!r}")
        values.append(float(value))
    if values[2] <= 0 or values[3] <= 0:
        raise PredictionsError(f"{where}: 'w' and 'h' must be positive, got {values[2]:g}, {values[3]:g}")
    if not 0 <= values[5] <= 1:
        raise PredictionsError(f"{where}: 'score' must be in [0, 1], got {values[5]:g}")
    if "corners" in grasp:
        try:
            corners = np.array(grasp["corners"], float)
        except (TypeError, ValueError):
            corners = np.zeros(0)
        if corners.shape != (4, 2) or not np.isfinite(corners).all():
            raise PredictionsError(f"{where}: 'corners' must be four finite [x, y] pairs")
        expected = grasps_to_corners(np.array(values[:5]))
        # p0 may sit on either jaw end: the same rectangle turned by 180 deg
        error = min(np.abs(corners - np.roll(expected, shift, axis=0)).max() for shift in (0, 2))
        if error > CORNER_TOLERANCE:
            raise PredictionsError(f"{where}: 'corners' are {error:.1f} px from the rectangle of (x, y, w, h, theta): "
                                   "another angle or size convention? (see grasp_viz/geometry.py)")
    return values


def matched(predictions: dict[str, Predictions], image_names: list[str], path) -> tuple[list[str], list[str]]:
    """``(names in the file but not the dataset, dataset images without predictions)``;
    a file that covers none of the images is an error."""
    names = set(image_names)
    unknown = sorted(set(predictions) - names)
    missing = [n for n in image_names if n not in predictions]
    if predictions and len(unknown) == len(predictions):
        raise PredictionsError(f"{path}: none of its {len(predictions)} images is in the dataset "
                               f"(first: {unknown[0]}); names must be the images' file names")
    return unknown, missing


def coverage(unknown: list[str], missing: list[str], total: int) -> str:
    """One line that says what the file and the dataset do not share."""
    text = f"predictions for {total - len(missing)} of {total} images"
    if missing:
        text += f"; {len(missing)} without predictions (first: {missing[0]})"
    if unknown:
        text += f"; {len(unknown)} in the file but not in the dataset (first: {unknown[0]})"
    return text
