"""Score a detector on labelled images with the paper's protocol (Sec. V-B).

One image at a time: the centre 320 x 320 crop (or the full image), the top-1 grasp mapped
back to the original image, and the rectangle metric against *all* of its GTs.

Beside the paper's top-1, the top-k accuracy (``RANKS``): whether a grasp that passes the metric
is among the k best candidates, in the order the top-1 is taken from. Top-1 far below top-3
says that the detector finds the grasp and ranks it low (issue 12), not that it misses it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grasp_viz.causes import Cause, cause_counts, failure_cause
from grasp_viz.data import Item
from grasp_viz.detector import Detector
from grasp_viz.metric import Overlap, accuracy, is_correct, paper_tables, top1_overlaps
from grasp_viz.predictions import Predictions


RANKS = (1, 3, 5, 10)  # the top-k accuracies reported


def first_correct(ranked: np.ndarray, gts: np.ndarray) -> int:
    """The 1-based rank of the first of the candidates ``(P, 5)`` (best first) that passes the
    rectangle metric against the image's GTs ``(G, 5)``; 0 when none does."""
    hits = np.flatnonzero(is_correct(ranked, gts)) if len(ranked) and len(gts) else []
    return int(hits[0]) + 1 if len(hits) else 0


@dataclass(frozen=True)
class Evaluation:
    ids: list[str]
    top1: np.ndarray  # (n, 5) top-1 grasp per image, original pixels
    scores: np.ndarray  # (n,) its score
    overlaps: list[Overlap]  # per image, the top-1 against every GT
    inside: np.ndarray  # (n,) bool: the top-1 lies inside the network input
    gts: list[np.ndarray]  # per image, its (G, 5) GTs
    ranks: np.ndarray  # (n,) int: the rank of the first right candidate among the RANKS[-1] best, 0: none

    @property
    def accuracy(self) -> float:
        return accuracy(self.overlaps)

    def correct(self, jaccard_threshold=0.25, angle_threshold=30.0) -> np.ndarray:
        """``(n,)`` bool per image."""
        return np.array([bool(o.correct(jaccard_threshold, angle_threshold).any()) for o in self.overlaps])

    def failures(self) -> list[str]:
        return [i for i, ok in zip(self.ids, self.correct()) if not ok]

    def tables(self) -> dict:
        return paper_tables(self.overlaps)

    def top_k(self) -> dict[int, float]:
        """``{k: share of the images with a right grasp among the k best candidates}`` for
        ``RANKS``; k = 1 is the top-1 accuracy."""
        return {k: float(((self.ranks >= 1) & (self.ranks <= k)).mean()) if len(self.ranks) else 0.0 for k in RANKS}

    def causes(self, jaccard_threshold=0.25, angle_threshold=30.0) -> list[Cause | None]:
        """Per image, why its top-1 fails (``causes.failure_cause``); ``None`` where it passes."""
        return [failure_cause(t if np.isfinite(t).all() else None, s, i, g, o, jaccard_threshold, angle_threshold)
                for t, s, i, g, o in zip(self.top1, self.scores, self.inside, self.gts, self.overlaps)]

    def to_json(self) -> dict:
        tables, causes = self.tables(), self.causes()
        return {
            "images": len(self.ids),
            "accuracy": self.accuracy,
            "table_i_jaccard_at_30deg": {f"{j:.2f}": v for j, v in tables["jaccard"].items()},
            "table_ii_angle_at_25pct": {f"{a:g}": v for a, v in tables["angle"].items()},
            "top_k": {str(k): v for k, v in self.top_k().items()},
            "failures": self.failures(),
            "causes": cause_counts(causes),
            "per_image": [
                {"id": i, "correct": bool(ok), "score": float(s) if np.isfinite(s) else None,  # None: no prediction
                 "top1": t.tolist() if np.isfinite(t).all() else None,
                 "best_jaccard": float(o.jaccard.max()) if o.jaccard.size else 0.0, "rank": int(r),
                 "cause": None if c is None else c.kind, "why": None if c is None else c.text}
                for i, ok, s, t, o, r, c in zip(self.ids, self.correct(), self.scores, self.top1, self.overlaps,
                                                self.ranks, causes)
            ],
        }

    def report(self) -> str:
        tables = self.tables()
        row = "  ".join(f"{100 * v:6.2f}" for v in tables["jaccard"].values())
        col = "  ".join(f"{100 * v:6.2f}" for v in tables["angle"].values())
        failures = self.failures()
        counts = ", ".join(f"{kind} {n}" for kind, n in cause_counts(self.causes()).items())
        return "\n".join([
            f"images: {len(self.ids)}   top-1 accuracy (Jaccard > 25 %, angle < 30 deg): {100 * self.accuracy:.2f} %",
            "Table I  (angle < 30 deg)   Jaccard >  20 %    25 %    30 %    35 %",
            f"                                   {row}",
            "Table II (Jaccard > 25 %)   angle   <  30      25      20      15      10 deg",
            f"                                   {col}",
            "a right grasp among the best " + ", ".join(f"{k}: {100 * v:.2f} %" for k, v in self.top_k().items()),
            f"failures ({len(failures)}): {' '.join(failures) if failures else '-'}",
            f"causes: {counts}",
        ])


def evaluate_items(detector: Detector, items: list[Item], full_image: bool = False) -> Evaluation:
    """Top-1 of every item (scale-1 images, e.g. Cornell's) against its GTs."""
    top1, scores, inside, ranks = [], [], [], []
    for item in items:
        prediction = detector.predict(item.image, full_image=full_image)
        order = prediction.order()
        top1.append(prediction.grasps[order[0]])
        scores.append(prediction.scores[order[0]])
        inside.append(prediction.inside[order[0]])
        ranks.append(first_correct(prediction.grasps[order[:RANKS[-1]]], item.grasps))
    return Evaluation(
        ids=[item.id for item in items],
        top1=np.array(top1).reshape(-1, 5),
        scores=np.array(scores),
        overlaps=top1_overlaps(top1, [item.grasps for item in items]),
        inside=np.array(inside, bool),
        gts=[item.grasps for item in items],
        ranks=np.array(ranks, int),
    )


def evaluate_predictions(items: list[Item], predictions: dict[str, Predictions], names: list[str]) -> Evaluation:
    """The same scoring for another detector's predictions (``predictions.load_predictions``,
    by image file name ``names[i]`` of ``items[i]``): the top-1 is the best-scoring grasp; an
    image without predictions fails (its top-1 and score are NaN)."""
    top1, scores, ranks = [], [], []
    for name, item in zip(names, items):
        p = predictions.get(name)
        order = [] if p is None else np.argsort(-np.asarray(p.scores), kind="stable")  # best first; ties: file order
        top1.append(p.grasps[order[0]] if len(order) else None)
        scores.append(p.scores[order[0]] if len(order) else np.nan)
        ranks.append(first_correct(np.asarray(p.grasps)[order[:RANKS[-1]]], item.grasps) if len(order) else 0)
    return Evaluation(
        ids=[item.id for item in items],
        top1=np.array([np.full(5, np.nan) if t is None else t for t in top1]).reshape(-1, 5),
        scores=np.array(scores, float),
        overlaps=top1_overlaps(top1, [item.grasps for item in items]),
        inside=np.array([t is not None for t in top1], bool),  # another detector's: all inside
        gts=[item.grasps for item in items],
        ranks=np.array(ranks, int),
    )
