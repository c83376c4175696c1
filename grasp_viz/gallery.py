"""The gallery: a page of images at once, one mosaic of thumbnails with their GTs and top-1.

The mosaic is one picture (``COLUMNS`` x ``ROWS`` tiles of ``TILE`` pixels with ``GAP``
between them), so the app sends one image per page and finds the tile under a click from
the pixel, as it hit-tests rectangles (viser's side-panel images have no click events; a
scene image has). Pure numpy and OpenCV: the app only shows what these functions return.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from grasp_viz.causes import CAUSES
from grasp_viz.geometry import grasps_to_corners
from grasp_viz.view import STYLES

TILE = (120, 160)  # (H, W) of a thumbnail: a quarter of Cornell's 480 x 640 on each axis
GAP = 6  # px between tiles, the page's background
COLUMNS, ROWS = 4, 3  # tiles per row and rows per page
BACKGROUND = (40, 40, 40)
# Sort keys: the hardest first, so that a page of failures starts with the worst.
SORT_KEYS = ("id", "score (lowest first)", "best Jaccard (lowest first)", "cause")


def sort_ids(ids: list[str], results: dict, key: str) -> list[str]:
    """``ids`` in the order of ``key`` (``SORT_KEYS``); ``results`` maps an id to its
    ``session.Result`` (ids without one go last, in their order). Ties keep dataset order."""
    if key not in SORT_KEYS:
        raise ValueError(f"sort key must be one of {SORT_KEYS}, not {key!r}")
    if key == "id":
        return list(ids)

    def value(id: str) -> tuple:
        r = results.get(id)
        if r is None:
            return (1, 0.0)
        if key == "score (lowest first)":
            return (0, -math.inf if r.top1 is None else r.score)
        if key == "best Jaccard (lowest first)":
            return (0, float(r.overlap.jaccard.max()) if r.overlap.jaccard.size else 0.0)
        cause = r.cause()
        return (0, len(CAUSES) if cause is None else CAUSES.index(cause.kind))  # failures by cause, then passes

    return sorted(ids, key=value)  # stable


def thumbnail(image: np.ndarray, gts: np.ndarray | None, top1: np.ndarray | None, correct: bool,
              caption: str = "") -> np.ndarray:
    """A ``TILE`` thumbnail of ``image (H, W, 3) uint8``: the image fitted inside it, its GT
    positives ``(G, 5)`` and its top-1 ``(5,)`` (correct or wrong, in Browse's colours) drawn,
    and ``caption`` on a dark band at the bottom."""
    th, tw = TILE
    scale = min(tw / image.shape[1], th / image.shape[0])
    h, w = round(image.shape[0] * scale), round(image.shape[1] * scale)
    tile = np.full((th, tw, 3), BACKGROUND, np.uint8)
    y0, x0 = (th - h) // 2, (tw - w) // 2
    tile[y0:y0 + h, x0:x0 + w] = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)

    def draw(grasps, style: str, thickness: int) -> None:
        # pixel centres: image x -> tile (x + 0.5) * scale - 0.5 + x0; drawn with 4 bits of sub-pixel
        corners = (grasps_to_corners(np.asarray(grasps, float).reshape(-1, 5)) + 0.5) * scale - 0.5 + [x0, y0]
        cv2.polylines(tile, list(np.round(corners * 16).astype(np.int32)), True, STYLES[style][1], thickness,
                      cv2.LINE_AA, shift=4)

    if gts is not None and len(gts):
        draw(gts, "gt_pos", 1)
    if top1 is not None:
        draw(top1, "top1_ok" if correct else "top1_wrong", 2)
    if caption:
        cv2.rectangle(tile, (0, th - 14), (tw - 1, th - 1), BACKGROUND, -1)
        cv2.putText(tile, caption, (3, th - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def mosaic(tiles: list[np.ndarray], columns: int = COLUMNS, rows: int = ROWS) -> np.ndarray:
    """The page: up to ``columns * rows`` ``TILE`` tiles, row by row, ``GAP`` apart and around.
    Returns ``(rows * (th + GAP) + GAP, columns * (tw + GAP) + GAP, 3)`` uint8; empty places
    stay background."""
    if len(tiles) > columns * rows:
        raise ValueError(f"{len(tiles)} tiles for a page of {columns} x {rows}")
    th, tw = TILE
    page = np.full((rows * (th + GAP) + GAP, columns * (tw + GAP) + GAP, 3), BACKGROUND, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = GAP + r * (th + GAP), GAP + c * (tw + GAP)
        page[y:y + th, x:x + tw] = tile
    return page


def tile_at(pixel, count: int, columns: int = COLUMNS) -> int | None:
    """The index of the tile under ``pixel (x, y)`` of a mosaic of ``count`` tiles, or ``None``
    on a gap, outside the page or past the last tile. Pixel centres are integers: tile 0
    holds x in [GAP - 0.5, GAP + tw - 0.5)."""
    th, tw = TILE
    x, y = float(pixel[0]) + 0.5 - GAP, float(pixel[1]) + 0.5 - GAP
    if x < 0 or y < 0:
        return None
    c, r = int(x // (tw + GAP)), int(y // (th + GAP))
    if x - c * (tw + GAP) >= tw or y - r * (th + GAP) >= th or c >= columns:
        return None
    index = r * columns + c
    return index if index < count else None


def page_count(n: int, per_page: int = COLUMNS * ROWS) -> int:
    """Pages for ``n`` images (at least 1, an empty page saying so)."""
    return max(1, math.ceil(n / per_page))
