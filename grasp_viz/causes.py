"""Why a top-1 grasp fails the rectangle metric: one cause per failed image.

The cause is read off the metric's own quantities (``metric.Overlap``: the top-1's Jaccard
and angle difference against every GT of its image) and the GTs' centres and sizes. The
first rule that holds names it:

1. ``NO_PREDICTION``: no candidate lies inside the network input (the paper discards those),
   or there is no prediction at all.
2. ``ANGLE``: some GT overlaps it enough (Jaccard > the metric's threshold); the angle is
   off (else the image would pass).
3. ``MISSING_LABEL``: it lies on the jaw line of two GTs, between them: slid along either's jaw
   direction (``geometry``'s ``v``) onto its centre it would pass against it, and it sits on
   opposite sides of the two, each within ``NEAR_LABELS_PX``. Cornell labels a few positions
   on an edge that a gripper can take anywhere along, and such a top-1 is a grasp on that edge
   between two labelled ones (issue 12: the model card counts them in the cross-validation).
4. ``SIZE_OFFSET``: some GT has the right angle (< the angle threshold) and is *within
   reach* -- the two rectangles' circumscribed circles meet, so they could overlap (the test
   ``geometry.jaccard`` uses to skip pairs) -- but the Jaccard is too low. The text says how,
   against the nearest-angle GT of highest Jaccard: moved onto that GT's centre the top-1
   would pass ("shifted", with how far along the GT's jaw and along its opening), or it would
   still not, being smaller ("too small") or larger ("too large") than the GT.
5. ``MISSING_LABEL``: confident (score >= ``CONFIDENT_SCORE``) and on the labelled object
   (centre within ``NEAR_LABELS_PX`` of a GT centre), yet none of rules 2-4 holds: a grasp
   unlike every label, often a good one nobody labelled (the paper's Fig. 5), which is what
   the review queue offers.
6. ``ANGLE``: some GT is within reach, every such GT at another angle.
7. ``OFF_OBJECT``: no GT within reach, and not a confident grasp near the labels.

An image without GTs fails by the metric; rule 7 names it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grasp_viz.geometry import angle_difference, directions, jaccard
from grasp_viz.metric import ANGLE_THRESHOLD, JACCARD_THRESHOLD, Overlap

ANGLE = "angle"
SIZE_OFFSET = "size/offset"
OFF_OBJECT = "off-object"
MISSING_LABEL = "likely missing label"
NO_PREDICTION = "no prediction inside the input"
CAUSES = (ANGLE, SIZE_OFFSET, OFF_OBJECT, MISSING_LABEL, NO_PREDICTION)  # the order of every count

# The shipped model's top-1 scores on the demo set: median 0.84 when correct, 0.58 when
# wrong (25 and 5 images); 0.7 sits between, so a "confident" failure is a surprising one.
CONFIDENT_SCORE = 0.7
# On Cornell folder 01 a GT's nearest neighbour on the same object is 18 px away at the
# median and 34 px at the 95th percentile, and a GT opens 33 px at the median: a centre
# within 50 px of a GT centre sits on the labelled object.
NEAR_LABELS_PX = 50.0


@dataclass(frozen=True)
class Cause:
    """Why one top-1 fails: ``kind`` is one of ``CAUSES``; ``gt`` the index of the GT the
    text refers to (``None``: none); ``text`` one line for the tool and ``eval``."""

    kind: str
    gt: int | None
    text: str


def failure_cause(top1, score: float, inside: bool, gts, overlap: Overlap,
                  jaccard_threshold: float = JACCARD_THRESHOLD, angle_threshold: float = ANGLE_THRESHOLD,
                  confident: float = CONFIDENT_SCORE) -> Cause | None:
    """The cause of a failed top-1 (module docstring), or ``None`` when it passes the metric.

    Args:
        top1: ``(5,)`` the top-1 grasp, or ``None`` for no prediction.
        score: its score.
        inside: whether it lies inside the network input (``Prediction.inside``).
        gts: ``(G, 5)`` the image's GTs.
        overlap: ``metric.overlap(top1, gts)``, ``(1, G)`` (``(0, G)`` without a top-1).
    """
    gts = np.asarray(gts, float).reshape(-1, 5)
    if top1 is None or not inside:
        return Cause(NO_PREDICTION, None, "no candidate lies inside the network input")
    if overlap.correct(jaccard_threshold, angle_threshold)[0]:
        return None
    top1 = np.asarray(top1, float)
    j, a = overlap.jaccard[0], overlap.angle[0]  # (G,)
    distance = np.hypot(*(gts[:, :2] - top1[:2]).T)  # (G,) centre to centre, px
    reach = (np.hypot(*gts[:, 2:4].T) + np.hypot(*top1[2:4])) / 2  # (G,) circumscribed radii summed
    if (j > jaccard_threshold).any():
        g = int(np.argmax(np.where(j > jaccard_threshold, -a, -np.inf)))
        return Cause(ANGLE, g, f"angle: overlaps GT {g} (Jaccard {j[g]:.2f}) but {a[g]:.0f}° off")
    between = _between_labels(top1, gts, jaccard_threshold, angle_threshold)
    if between is not None:
        (g, along_g), (k, along_k) = between
        return Cause(MISSING_LABEL, g, f"likely missing label: between GT {g} and GT {k} on their jaw line "
                     f"({along_g:.0f} and {along_k:.0f} px along it), matching neither")
    fits = (a < angle_threshold) & (distance < reach)  # (G,) right angle, within reach
    if fits.any():
        g = int(np.lexsort((distance, -j, ~fits))[0])  # fitting first, highest Jaccard, nearest
        return Cause(SIZE_OFFSET, g, _size_or_offset(top1, gts[g], g, j[g], distance[g], jaccard_threshold))
    if len(gts) and score >= confident and distance.min() <= NEAR_LABELS_PX:
        g = int(np.argmin(distance))
        return Cause(MISSING_LABEL, g, f"likely missing label: score {score:.2f}, {distance[g]:.0f} px from GT {g}, "
                     "matching no GT")
    if (distance < reach).any():
        g = int(np.argmin(np.where(distance < reach, distance, np.inf)))
        return Cause(ANGLE, g, f"angle: every GT within reach is at another angle (GT {g}: {a[g]:.0f}° off)")
    if not len(gts):
        return Cause(OFF_OBJECT, None, "off-object: the image has no GT")
    g = int(np.argmin(distance))
    return Cause(OFF_OBJECT, g, f"off-object: overlaps no GT (nearest, GT {g}, {distance[g]:.0f} px away)")


def _axes(top1: np.ndarray, gts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(G, 2)`` each GT's jaw direction ``v`` and opening direction ``u``
    (``geometry.directions``), ``v`` oriented like the top-1's own: ``v`` and ``-v`` are one line, and GTs at
    -89 and 89 deg, whose ``v`` point opposite ways, must agree on which side is which."""
    opening, jaw = directions(gts)
    own = directions(top1)[1]
    return jaw * np.where(jaw @ own < 0, -1.0, 1.0)[:, None], opening


def _between_labels(top1: np.ndarray, gts: np.ndarray, jaccard_threshold: float,
                    angle_threshold: float) -> tuple[tuple[int, float], tuple[int, float]] | None:
    """Rule 3: the nearest GT on each side of the top-1 along the jaw among those it passes
    against once slid along their jaw onto their centre, as ``((g, px), (k, px))``, ``g < k``,
    px the distance slid; ``None`` when one side has none."""
    jaw, _ = _axes(top1, gts)
    along = ((top1[:2] - gts[:, :2]) * jaw).sum(axis=1)  # (G,) signed px from each GT's centre
    slid = np.repeat(top1[None], len(gts), axis=0)
    slid[:, :2] -= along[:, None] * jaw
    pair = np.eye(len(gts), dtype=bool)  # each slid copy against its own GT only: (G, 1) overlaps
    own = Overlap(jaccard(slid, gts, pair).diagonal()[:, None], angle_difference(slid[:, 4], gts[:, 4])[:, None])
    onto = own.correct(jaccard_threshold, angle_threshold) & (np.abs(along) <= NEAR_LABELS_PX)
    sides = [np.flatnonzero(onto & side) for side in (along > 0, along < 0)]
    if not all(len(side) for side in sides):
        return None
    g, k = sorted(int(side[np.argmin(np.abs(along[side]))]) for side in sides)
    return (g, abs(along[g])), (k, abs(along[k]))


def _size_or_offset(top1: np.ndarray, gt: np.ndarray, g: int, j: float, distance: float,
                    jaccard_threshold: float) -> str:
    """Which of the size/offset sub-kinds: would the top-1, moved onto the GT's centre, pass?"""
    moved = np.array([*gt[:2], *top1[2:]])
    ratio = top1[2] * top1[3] / (gt[2] * gt[3])
    if jaccard(moved[None], gt[None])[0, 0] > jaccard_threshold:
        jaw, opening = (axis[0] for axis in _axes(top1, gt[None]))
        along, across = (abs((top1[:2] - gt[:2]) @ axis) for axis in (jaw, opening))
        how = f"shifted {distance:.0f} px off GT {g} ({along:.0f} along its jaw, {across:.0f} along its opening)"
    else:
        how = f"too {'small' if ratio < 1 else 'large'} ({ratio:.2f}× the area of GT {g})"
    return f"size/offset: {how}, Jaccard {j:.2f}"


def cause_counts(causes) -> dict[str, int]:
    """``{cause: number of images}`` over ``Cause | None`` per image (``None``: passed), every
    cause listed, in ``CAUSES`` order."""
    counts = dict.fromkeys(CAUSES, 0)
    for cause in causes:
        if cause is not None:
            counts[cause.kind] += 1
    return counts
