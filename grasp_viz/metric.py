"""The rectangle metric of the Cornell benchmark (Zhou et al. 2018, Sec. V-B).

A predicted grasp is correct when some *single* ground-truth grasp has an angle difference
(mod 180 deg) below ``angle_threshold`` **and** a Jaccard index above ``jaccard_threshold``.
Both inequalities are strict, as in the paper ("< 30 deg", "> 25 %"). An image is correct
when its top-1 prediction is; an image with no prediction or no ground truth is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grasp_viz.geometry import angle_difference, jaccard, jaccard_bound

JACCARD_THRESHOLD = 0.25
ANGLE_THRESHOLD = 30.0  # degrees
TABLE_I_JACCARDS = (0.20, 0.25, 0.30, 0.35)  # the paper's Table I row, at 30 deg
TABLE_II_ANGLES = (30.0, 25.0, 20.0, 15.0, 10.0)  # the paper's Table II column, at 25 %


@dataclass(frozen=True)
class Overlap:
    """A prediction against every GT of its image: ``jaccard`` and ``angle`` are ``(P, G)``."""

    jaccard: np.ndarray
    angle: np.ndarray

    def correct(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD):
        """``(P,)`` bool: some single GT passes both tests."""
        ok = (self.jaccard > jaccard_threshold) & (self.angle < angle_threshold)
        return ok.any(axis=1)


def overlap(preds, gts) -> Overlap:
    """Jaccard and angle difference of each prediction ``(P, 5)`` against each GT ``(G, 5)``."""
    preds, gts = np.asarray(preds, float).reshape(-1, 5), np.asarray(gts, float).reshape(-1, 5)
    return Overlap(jaccard(preds, gts), angle_difference(preds[:, None, 4], gts[None, :, 4]))


def is_correct(preds, gts, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD):
    """``(P,)`` bool for predictions ``(P, 5)`` against one image's GTs ``(G, 5)``."""
    return overlap(preds, gts).correct(jaccard_threshold, angle_threshold)


# Two candidates (of two TTA views, or of one image for the re-ranker's cluster feature) are the
# same grasp by a rule twice as strict as the benchmark's: it tells the grasp found from its near
# misses 10-25 px away, which the benchmark's rule would count as one.
AGREE_JACCARD = 2 * JACCARD_THRESHOLD
AGREE_ANGLE = ANGLE_THRESHOLD / 2  # degrees
# geometry.jaccard_bound can fall a rounding error (1e-15) under the Jaccard index where it is
# exact, for aligned rectangles: a pair at the threshold is not ruled out by that error.
BOUND_ROUNDING = 1e-9


def agree(a, b, where: np.ndarray | None = None) -> np.ndarray:
    """``(M, N)`` bool: grasps ``a (M, 5)`` and ``b (N, 5)`` are the same grasp by the rule above
    (``AGREE_JACCARD``, ``AGREE_ANGLE``); ``where (M, N)`` bool: only those pairs are worked out,
    the others are False."""
    a, b = np.asarray(a, float).reshape(-1, 5), np.asarray(b, float).reshape(-1, 5)
    turned = angle_difference(a[:, None, 4], b[None, :, 4]) < AGREE_ANGLE
    turned = turned if where is None else turned & where
    # Polygons only where the angle agrees and the bound leaves the Jaccard index room to pass:
    # the bound is one pass of array operations over all pairs, the polygons many
    # (geometry.intersection_areas), and the bound rules out most of the pairs whose angle agrees.
    possible = turned & (jaccard_bound(a, b) > AGREE_JACCARD - BOUND_ROUNDING)
    return jaccard(a, b, where=possible) > AGREE_JACCARD


def agree_first(grasps, k: int) -> np.ndarray:
    """``(k, N)`` bool: ``agree(grasps[:k], grasps)`` for ``(N, 5)`` grasps, with less polygon
    work (the re-ranker's 10 of 20 best candidates: 145 pairs instead of 200, the ``k x k``
    block's 45 above its diagonal and the 100 beyond it). The rule is symmetric and a grasp is the
    same as itself, so only the pairs ``i < j`` are worked out: the ``k x k`` block is mirrored and
    its diagonal is True (also for a grasp of zero area, which ``agree`` would call no grasp)."""
    grasps = np.asarray(grasps, float).reshape(-1, 5)
    k = min(k, len(grasps))
    out = agree(grasps[:k], grasps, where=np.arange(len(grasps))[None, :] > np.arange(k)[:, None])
    out[:, :k] |= out[:, :k].T | np.eye(k, dtype=bool)
    return out


def top1_overlaps(top1, gts_per_image) -> list[Overlap]:
    """One ``Overlap`` per image for its top-1 grasp ``(5,)``, or ``None`` for no prediction."""
    if len(top1) != len(gts_per_image):
        raise ValueError(f"{len(top1)} predictions for {len(gts_per_image)} images")
    return [overlap(np.empty((0, 5)) if p is None else p, g) for p, g in zip(top1, gts_per_image)]


def images_correct(overlaps: list[Overlap], jaccard_threshold=JACCARD_THRESHOLD,
                   angle_threshold=ANGLE_THRESHOLD) -> np.ndarray:
    """``(n,)`` bool: whether each image's top-1 passes (its ``Overlap`` is ``(1, G)``, or
    ``(0, G)`` without a prediction). Every (image, GT) pair goes into one flat array, so a
    threshold pair costs a few array operations, not one call per image (10,000 images)."""
    jaccards = np.concatenate([np.zeros(0)] + [o.jaccard.reshape(-1) for o in overlaps])
    angles = np.concatenate([np.zeros(0)] + [o.angle.reshape(-1) for o in overlaps])
    image = np.repeat(np.arange(len(overlaps)), [o.jaccard.size for o in overlaps])
    hit = (jaccards > jaccard_threshold) & (angles < angle_threshold)
    return np.bincount(image[hit], minlength=len(overlaps)) > 0


def accuracy(overlaps: list[Overlap], jaccard_threshold=JACCARD_THRESHOLD,
             angle_threshold=ANGLE_THRESHOLD) -> float:
    """Fraction of images whose top-1 prediction is correct."""
    if not overlaps:
        raise ValueError("accuracy of an empty set of images")
    hits = [bool(o.correct(jaccard_threshold, angle_threshold).any()) for o in overlaps]
    return float(np.mean(hits))


def paper_tables(overlaps: list[Overlap]) -> dict[str, dict[float, float]]:
    """The paper's Table I row (Jaccard 20-35 % at 30 deg) and Table II column (angle 30-10 deg
    at 25 %), as ``{"jaccard": {0.2: acc, ...}, "angle": {30.0: acc, ...}}``."""
    return {
        "jaccard": {j: accuracy(overlaps, j, ANGLE_THRESHOLD) for j in TABLE_I_JACCARDS},
        "angle": {a: accuracy(overlaps, JACCARD_THRESHOLD, a) for a in TABLE_II_ANGLES},
    }
