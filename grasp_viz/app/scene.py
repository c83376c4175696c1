"""Drawing helpers shared by the panels: pixels <-> world, rectangles as line segments, the
image node and the camera.

World units are image pixels: the image lies in the plane z = 0 with pixel (u, v) at world
(u, v), seen from above by a near-orthographic camera (viser has no orthographic one).
"""

from __future__ import annotations

import numpy as np
import viser

from grasp_viz.augment import invert, warp_grasps
from grasp_viz.geometry import grasps_to_corners

CAMERA_DISTANCE = 1200.0  # px above the image; fov chosen so the image height fills the view
OVERLAY_Z = -1.0  # overlays float 1 px towards the camera, so they never z-fight the image


def ray_to_pixel(origin, direction) -> np.ndarray | None:
    """Where a click ray meets the image plane z = 0, in pixels (``None`` if parallel)."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    if abs(d[2]) < 1e-9:
        return None
    return o[:2] + (-o[2] / d[2]) * d[:2]


def rectangle_segments(grasps: np.ndarray) -> np.ndarray:
    """``(N, 5)`` grasps -> ``(4N, 2, 3)`` line segments of their outlines at ``OVERLAY_Z``."""
    corners = grasps_to_corners(np.asarray(grasps, float).reshape(-1, 5))  # (N, 4, 2)
    ends = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)  # (N, 4, 2, 2)
    z = np.full(ends.shape[:-1] + (1,), OVERLAY_Z)
    return np.concatenate([ends, z], -1).reshape(-1, 2, 3).astype(np.float32)


def grid_segments(matrix: np.ndarray, grid: tuple[int, int], stride: int) -> np.ndarray:
    """The feature grid's cell borders, mapped from network-input to image pixels."""
    h, w = grid
    back = np.linalg.inv(np.vstack([matrix, [0, 0, 1]]))[:2]
    lines = [[(x * stride, 0), (x * stride, h * stride)] for x in range(w + 1)]
    lines += [[(0, y * stride), (w * stride, y * stride)] for y in range(h + 1)]
    pts = np.array(lines, float) @ back[:, :2].T + back[:, 2]  # (L, 2, 2)
    return np.concatenate([pts, np.full(pts.shape[:-1] + (1,), OVERLAY_Z)], -1).astype(np.float32)


def to_image(grasps: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Grasps in network-input pixels -> image pixels (``matrix``: image -> network input)."""
    return warp_grasps(grasps, invert(matrix))


class Overlays:
    """One tab's overlay nodes, each sent to the browser only when what it shows changed: a
    slider move resends the predictions, not the anchors or the labels."""

    def __init__(self, scene):
        self.scene = scene
        self.sent: dict[str, tuple] = {}  # node name -> what it shows now

    def changed(self, name: str, state) -> bool:
        """Whether node ``name`` must be (re)sent to show ``state``; remembers it if so."""
        old = self.sent.get(name)
        same = old is not None and len(old) == len(state) and all(
            np.array_equal(a, b) if isinstance(a, np.ndarray) or isinstance(b, np.ndarray) else a == b
            for a, b in zip(old, state))
        if not same:
            self.sent[name] = state
        return not same

    def lines(self, name: str, segments, colour, visible: bool = True, thickness: float = 2.0,
              behind: bool = False) -> None:
        """One line-segments node; an empty one is hidden (viser wants at least one segment).
        ``behind``: half a pixel further from the camera, under the nodes at ``OVERLAY_Z``."""
        segments, visible = np.asarray(segments, np.float32).reshape(-1, 2, 3), bool(visible)
        if len(segments) == 0:
            segments, visible = np.zeros((1, 2, 3), np.float32), False
        if self.changed(name, (visible, tuple(colour), thickness, behind, segments if visible else None)):
            self.scene.add_line_segments(name, segments, colour, thickness=thickness, thickness_units="screen",
                                         visible=visible, position=(0.0, 0.0, 0.5 if behind else 0.0))

    def rects(self, name: str, grasps, colour, visible: bool = True, thickness: float = 2.0,
              behind: bool = False) -> None:
        """The outlines of ``(N, 5)`` grasps as one node (hidden when not ``visible``)."""
        self.lines(name, rectangle_segments(grasps) if visible else np.zeros((0, 2, 3)), colour, visible, thickness,
                   behind)

    def remove(self, name: str) -> None:
        if self.sent.pop(name, None) is not None:
            self.scene.remove_by_name(name)

    def clear(self) -> None:
        """Every overlay gone (all of them live under /overlay)."""
        self.scene.remove_by_name("/overlay")
        self.sent.clear()


def look_down(client: viser.ClientHandle, size: tuple[int, int]) -> None:
    """Point a tab's camera straight down at the whole image, its height filling the view."""
    h, w = size
    camera = client.camera
    with client.atomic():
        camera.up_direction = (0.0, -1.0, 0.0)
        camera.position = (w / 2, h / 2, -CAMERA_DISTANCE)
        camera.look_at = (w / 2, h / 2, 0.0)
        camera.fov = float(2 * np.arctan(0.575 * h / CAMERA_DISTANCE))
        camera.near, camera.far = 1.0, 10 * CAMERA_DISTANCE  # far > distance, or the page is blank
