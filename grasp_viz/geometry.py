"""Grasp rectangles: the one angle convention of grasp-viz, and the math on it.

Convention (used everywhere in grasp-viz; other conventions are converted at the edges)
--------------------------------------------------------------------------------------
* Image pixels, x to the right, y down. Integer coordinates are pixel centres, as in
  OpenCV and in the Cornell label files (which are read as they are, with no -1 shift).
* A grasp is ``(x, y, w, h, theta)``: centre ``(x, y)``; ``w`` the opening width, along the
  direction in which the plates move (the Cornell edge p0->p1); ``h`` the jaw (plate) size,
  the edge p1->p2; ``theta`` in **degrees**, the angle of p0->p1 from the image x-axis,
  counter-clockwise *as seen on screen* positive, normalised to ``[-90, 90)``.
* Because y points down, the opening direction is ``u = (cos t, -sin t)`` and the jaw
  direction ``v = (sin t, cos t)`` (``u`` turned 90 deg clockwise on screen). Corners:
  ``p0 = c - w/2 u - h/2 v``, ``p1 = p0 + w u``, ``p2 = p1 + h v``, ``p3 = p0 + h v``.
* A grasp equals itself turned by 180 deg (a parallel gripper is symmetric), which is why
  ``theta`` lives in a half-open range of 180 deg and angle differences are taken mod 180.

Worked example: ``(100, 50, 40, 10, 30)``. ``u = (0.866, -0.5)``, ``v = (0.5, 0.866)``;
``p0 = (80.18, 55.67)``, ``p1 = (114.82, 35.67)``, ``p2 = (119.82, 44.33)``,
``p3 = (85.18, 64.33)``: the opening edge p0->p1 rises to the right on screen, so ``theta``
is positive. The same grasp written with ``theta = -150`` or ``210`` normalises to 30.

Functions take numpy arrays or torch tensors of shape ``(..., 5)`` / ``(..., 4, 2)`` and
return the same kind; ``jaccard`` is exact polygon geometry (rectangles clipped by rectangles)
and returns numpy.
"""

from __future__ import annotations

import numpy as np
import torch

ANGLE_RANGE = (-90.0, 90.0)  # half-open: [-90, 90)


def array_module(a):
    """The array namespace of ``a``: torch for tensors, numpy otherwise."""
    return torch if isinstance(a, torch.Tensor) else np


def normalize_angle(theta):
    """Map angles in degrees to ``[-90, 90)``, the period of a grasp (180 deg)."""
    return (theta + 90.0) % 180.0 - 90.0


def angle_difference(a, b):
    """Distance between grasp angles in degrees, modulo 180, in ``[0, 90]``; broadcasts."""
    return abs(normalize_angle(a - b))


def directions(grasps):
    """Each grasp's opening direction ``u = (cos t, -sin t)`` and jaw direction ``v = (sin t,
    cos t)``, unit vectors of the convention above. Worked example: ``theta = 90`` opens along
    ``u = (0, -1)`` (up on screen) with jaws along ``v = (1, 0)``.

    Args:
        grasps: ``(..., 5)``.
    Returns:
        ``u`` and ``v``, ``(..., 2)`` each.
    """
    xp = array_module(grasps)
    t = xp.deg2rad(grasps[..., 4])
    c, s = xp.cos(t), xp.sin(t)
    return xp.stack([c, -s], -1), xp.stack([s, c], -1)


def grasps_to_corners(grasps):
    """Corners of grasp rectangles.

    Args:
        grasps: ``(..., 5)`` as ``(x, y, w, h, theta)``.
    Returns:
        ``(..., 4, 2)`` corners ``[p0, p1, p2, p3]``, p0->p1 the opening edge.
    """
    xp = array_module(grasps)
    u, v = directions(grasps)
    u, v = u * grasps[..., 2:3], v * grasps[..., 3:4]  # the opening edge p0->p1, the jaw edge p1->p2
    p0 = grasps[..., :2] - (u + v) / 2
    return xp.stack([p0, p0 + u, p0 + u + v, p0 + v], -2)


def half_extents(grasps):
    """Half the width and height of each grasp's axis-aligned bounding box: its corners
    (``grasps_to_corners``) span ``x +- ex`` and ``y +- ey``, without working them out.
    Worked example: ``(0, 0, 10, 4, 90)`` opens along y, so ``(ex, ey) = (2, 5)``.

    Args:
        grasps: ``(..., 5)``.
    Returns:
        ``(..., 2)`` ``(ex, ey)``.
    """
    xp = array_module(grasps)
    t = xp.deg2rad(grasps[..., 4])
    c, s = xp.abs(xp.cos(t)), xp.abs(xp.sin(t))
    w, h = xp.abs(grasps[..., 2]), xp.abs(grasps[..., 3])
    return xp.stack([w * c + h * s, w * s + h * c], -1) / 2


def corners_to_grasps(corners):
    """Project quadrilaterals ``[p0, p1, p2, p3]`` to grasps.

    Cornell labels are hand-clicked quadrilaterals, not exact rectangles, so this is a
    projection, exact for rectangles:

    * centre = mean of the four corners;
    * opening direction = mean of the two opening edges ``p1 - p0`` and ``p2 - p3``;
      ``theta`` is its angle and ``w`` the mean length of those two edges;
    * ``h`` = mean extent of the two jaw edges ``p2 - p1`` and ``p3 - p0`` perpendicular
      to the opening, so a parallelogram keeps its area.

    The corner order may run either way round (clockwise or counter-clockwise on screen).

    Args:
        corners: ``(..., 4, 2)``.
    Returns:
        ``(..., 5)`` grasps with ``theta`` in ``[-90, 90)``.
    """
    xp = array_module(corners)
    p0, p1, p2, p3 = (corners[..., i, :] for i in range(4))
    centre = corners.mean(-2)
    opening = (p1 - p0 + p2 - p3) / 2
    w = (_norm(p1 - p0) + _norm(p2 - p3)) / 2
    t = xp.arctan2(-opening[..., 1], opening[..., 0])  # minus: y points down
    jaw = (p2 - p1 + p3 - p0) / 2
    h = abs(jaw[..., 0] * xp.sin(t) + jaw[..., 1] * xp.cos(t))  # component along v
    theta = normalize_angle(xp.rad2deg(t))
    return xp.stack([centre[..., 0], centre[..., 1], w, h, theta], -1)


def _norm(v):
    return (v[..., 0] ** 2 + v[..., 1] ** 2) ** 0.5


def jaccard(a, b, where: np.ndarray | None = None) -> np.ndarray:
    """Exact Jaccard index (intersection over union) of rotated rectangles.

    Pairs whose circumscribed circles are apart are 0 without polygon work, which keeps an
    anchors-by-GTs matrix cheap.

    Args:
        a: ``(M, 5)`` grasps.
        b: ``(N, 5)`` grasps.
        where: ``(M, N)`` bool, the pairs wanted (default: all); the others are 0 unworked.
    Returns:
        ``(M, N)`` float64 in ``[0, 1]``.
    """
    a, b = _as_numpy(a).reshape(-1, 5), _as_numpy(b).reshape(-1, 5)
    out = np.zeros((len(a), len(b)))
    if out.size == 0:
        return out
    radius_a = np.hypot(a[:, 2], a[:, 3]) / 2  # (M,)
    radius_b = np.hypot(b[:, 2], b[:, 3]) / 2  # (N,)
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])  # (M, N)
    near = dist < radius_a[:, None] + radius_b[None, :]
    i, j = np.nonzero(near if where is None else near & where)
    if len(i) == 0:
        return out
    corners = grasps_to_corners(np.concatenate([a[i], b[j]]))  # (2P, 4, 2): the pairs' only
    inter = intersection_areas(corners[:len(i)], corners[len(i):])
    union = a[i, 2] * a[i, 3] + b[j, 2] * b[j, 3] - inter
    out[i, j] = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    return np.clip(out, 0.0, 1.0)


def jaccard_bound(a, b) -> np.ndarray:
    """An upper bound of ``jaccard(a, b)`` in a few array operations, without polygons.

    The intersection lies inside ``a`` and inside the slabs that ``b`` spans along ``a``'s two
    axes ``u`` and ``v``, so its area is at most ``a``'s extent on each axis clipped to ``b``'s,
    multiplied; the Jaccard index grows with the intersection, so that area bounds it. Exact
    where the two are aligned (angles equal or 90 deg apart). Worked example: ``(0, 0, 10, 10,
    0)`` against itself turned by 45 deg: ``b`` spans 14.1 px on each axis, the bound is the whole
    square, 1, where the exact Jaccard is 0.71 (the octagon 82.8 over 117.2).

    Args:
        a: ``(M, 5)`` grasps; b: ``(N, 5)``.
    Returns:
        ``(M, N)`` float64 in ``[0, 1]``, at least ``jaccard(a, b)`` (to rounding, 1e-15).
    """
    a, b = _as_numpy(a).reshape(-1, 5)[:, None], _as_numpy(b).reshape(-1, 5)[None]  # (M, 1, 5), (1, N, 5)
    t, turn = np.deg2rad(a[..., 4]), np.deg2rad(b[..., 4] - a[..., 4])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    along_u = dx * np.cos(t) - dy * np.sin(t)  # b's centre on a's axes, u = (cos t, -sin t)
    along_v = dx * np.sin(t) + dy * np.cos(t)  # v = (sin t, cos t)
    cos, sin = np.abs(np.cos(turn)), np.abs(np.sin(turn))
    half_u, half_v = (b[..., 2] * cos + b[..., 3] * sin) / 2, (b[..., 2] * sin + b[..., 3] * cos) / 2

    def overlap(centre, half, size):  # of [centre - half, centre + half] and a's [-size/2, size/2]
        return np.clip(np.minimum(size / 2, centre + half) - np.maximum(-size / 2, centre - half), 0.0, None)

    area_a, area_b = a[..., 2] * a[..., 3], b[..., 2] * b[..., 3]
    inter = np.minimum(overlap(along_u, half_u, a[..., 2]) * overlap(along_v, half_v, a[..., 3]),
                       np.minimum(area_a, area_b))
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


ON_LINE = 1e-6  # px: an edge this close to a line of the other rectangle runs along it


def intersection_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Areas of the intersections of rectangles ``a[n]`` and ``b[n]``, each ``(N, 4, 2)``
    corners in ``grasps_to_corners``' order (the turn ``u -> v`` is positive: each rectangle's
    interior lies on the left of its edges).

    By Green's theorem the area is half the integral of ``x dy - y dx`` around the boundary of
    the intersection, which is made of the parts of ``a``'s edges inside ``b`` and of ``b``'s
    edges inside ``a``. Each edge is cut to the other rectangle by its four half-planes at once
    (Cyrus-Beck), for all pairs in a few array operations. An edge that runs along an edge of
    the other rectangle is counted once, as ``a``'s, where both interiors lie on its left (the
    same direction): identical rectangles give their area, rectangles touching along an edge 0.

    Returns:
        ``(N,)`` float64.
    """
    origin = a.mean(axis=1, keepdims=True)  # coordinates about a's centre: small, no cancellation
    a, b = a - origin, b - origin
    n = len(a)
    # a's edges cut to b and b's to a, in one pass over 2N pairs
    both = _boundary_inside(np.concatenate([a, b]), np.concatenate([b, a]), np.arange(2 * n) < n)
    return np.abs(both[:n] + both[n:]) / 2


def _boundary_inside(p: np.ndarray, q: np.ndarray, shared: np.ndarray) -> np.ndarray:
    """``(N,)`` the sum over ``p``'s 4 edges of ``x dy - y dx`` along their parts inside ``q``
    (``(N, 4, 2)`` corners each); ``shared (N,)``: whether a part along an edge of ``q`` counts."""
    shared = shared[:, None, None]
    start, end = p[:, :, None], np.roll(p, -1, axis=1)[:, :, None]  # (N, 4, 1, 2): p's edges
    corner, edge = q[:, None], (np.roll(q, -1, axis=1) - q)[:, None]  # (N, 1, 4, 2): q's edges

    def side(x):  # (N, 4, 4): > 0 on the inside of q's edge line
        return edge[..., 0] * (x[..., 1] - corner[..., 1]) - edge[..., 1] * (x[..., 0] - corner[..., 0])

    length = np.maximum(np.sqrt((edge ** 2).sum(axis=-1)), 1e-12)
    s0, s1 = side(start) / length, side(end) / length  # signed distances from q's edge lines
    # An edge on a line of q (within ON_LINE px at both ends) is judged by the rule above, not
    # cut: the crossing of two almost equal lines is anywhere, and a's and b's cuts would not meet.
    along = (np.abs(s0) <= ON_LINE) & (np.abs(s1) <= ON_LINE)
    direction = ((end - start) * edge).sum(axis=-1)  # along q's edge (> 0) or against it
    s0, s1 = np.where(along, 1.0, s0), np.where(along, 1.0, s1)
    rate = s1 - s0  # along p's edge, the distance is s0 + t (s1 - s0), t in [0, 1]
    t = -s0 / np.where(rate == 0, 1.0, rate)  # where the edge crosses the line
    empty = ((rate == 0) & (s0 < 0)) | (along & ~(shared & (direction > 0)))
    t0 = np.maximum(np.where(rate > 0, t, 0.0).max(axis=2), 0.0)  # (N, 4): enters the last line
    t1 = np.minimum(np.where(rate < 0, t, 1.0).min(axis=2), 1.0)  # leaves the first
    keep = (t1 > t0) & ~empty.any(axis=2)
    d = (end - start)[:, :, 0]
    x0, x1 = start[:, :, 0] + t0[..., None] * d, start[:, :, 0] + t1[..., None] * d  # (N, 4, 2)
    cross = x0[..., 0] * x1[..., 1] - x0[..., 1] * x1[..., 0]
    return np.where(keep, cross, 0.0).sum(axis=1)


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def contains(grasps, point) -> np.ndarray:
    """Which rectangles hold a point (their border included).

    Args:
        grasps: ``(N, 5)``; point: ``(2,)`` pixels.
    Returns:
        ``(N,)`` bool.
    """
    g = _as_numpy(grasps).reshape(-1, 5)
    d = np.asarray(point, dtype=np.float64) - g[:, :2]  # (N, 2)
    t = np.deg2rad(g[:, 4])
    along = d[:, 0] * np.cos(t) - d[:, 1] * np.sin(t)  # component along u = (cos t, -sin t)
    across = d[:, 0] * np.sin(t) + d[:, 1] * np.cos(t)  # along v = (sin t, cos t)
    return (np.abs(along) <= g[:, 2] / 2 + 1e-9) & (np.abs(across) <= g[:, 3] / 2 + 1e-9)


def grasp_from_opening(p0, p1, h: float) -> np.ndarray:
    """The grasp whose opening edge runs from jaw ``p0`` to jaw ``p1`` (pixels), jaw size ``h``.

    Returns:
        ``(5,)``: centre = the midpoint, ``w = |p1 - p0|``, theta = the angle of p0->p1.
    """
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    theta = normalize_angle(np.rad2deg(np.arctan2(-d[1], d[0])))  # minus: y points down
    return np.array([*(p0 + p1) / 2, np.hypot(*d), float(h), theta])
