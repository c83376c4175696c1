"""Two models on the same images, paired: which failures B fixes, which successes it breaks,
and whether the difference is more than chance.

Both models are scored on the same images with the same GTs, so the test is paired: only
the discordant images count (A wrong and B right: "fixed by B"; A right and B wrong:
"broken by B"). Under the null hypothesis that neither model is better, each discordant
image is a fair coin, and the exact two-sided sign test gives

    p = min(1, 2 * sum_{i <= min(fixed, broken)} C(n, i) / 2^n),   n = fixed + broken,

(no discordant image: p = 1). The paper's Tables I and II are compared cell by cell, each
cell with its own discordant images and p-value (the cells are not independent tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grasp_viz.metric import (ANGLE_THRESHOLD, JACCARD_THRESHOLD, TABLE_I_JACCARDS, TABLE_II_ANGLES, Overlap,
                              images_correct)

PREDICTIONS_SUFFIX = ".json"  # what --compare names: a predictions file, else a checkpoint


def is_predictions_file(path) -> bool:
    """Whether ``--compare PATH`` names another detector's predictions (``predictions.py``)
    rather than a grasp-viz checkpoint."""
    return Path(path).suffix.lower() == PREDICTIONS_SUFFIX


def sign_test(fixed: int, broken: int) -> float:
    """Exact two-sided sign test p-value of ``fixed`` against ``broken`` discordant pairs."""
    n = fixed + broken
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(fixed, broken) + 1))
    return min(1.0, 2 * tail / 2 ** n)  # exact integers up to the one division


@dataclass(frozen=True)
class Cell:
    """One threshold pair: both accuracies, the discordant counts and their sign test."""

    a: float
    b: float
    fixed: int
    broken: int

    @property
    def difference(self) -> float:
        """B - A, as a fraction of the images (``(fixed - broken) / n``)."""
        return self.b - self.a

    @property
    def p_value(self) -> float:
        return sign_test(self.fixed, self.broken)


@dataclass(frozen=True)
class Comparison:
    """Models A and B on ``n`` images: ``a[i]`` and ``b[i]`` are each one's top-1 of image
    ``ids[i]`` against its GTs (``metric.Overlap``, ``(1, G)``, or ``(0, G)`` without a top-1)."""

    ids: list[str]
    a: list[Overlap]
    b: list[Overlap]

    def __post_init__(self):
        if not len(self.ids) == len(self.a) == len(self.b):
            raise ValueError(f"{len(self.ids)} images, {len(self.a)} results of A and {len(self.b)} of B")

    def correct(self, jaccard_threshold=JACCARD_THRESHOLD,
                angle_threshold=ANGLE_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
        """``(n,)`` bool per image for A, and for B."""
        return (images_correct(self.a, jaccard_threshold, angle_threshold),
                images_correct(self.b, jaccard_threshold, angle_threshold))

    def _ids(self, want_a: bool, want_b: bool, jaccard_threshold: float, angle_threshold: float) -> list[str]:
        a, b = self.correct(jaccard_threshold, angle_threshold)
        return [i for i, x, y in zip(self.ids, a, b) if x == want_a and y == want_b]

    def fixed(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> list[str]:
        """Images A gets wrong and B right."""
        return self._ids(False, True, jaccard_threshold, angle_threshold)

    def broken(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> list[str]:
        """Images A gets right and B wrong."""
        return self._ids(True, False, jaccard_threshold, angle_threshold)

    def both_wrong(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> list[str]:
        return self._ids(False, False, jaccard_threshold, angle_threshold)

    def both_right(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> list[str]:
        return self._ids(True, True, jaccard_threshold, angle_threshold)

    def cell(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> Cell:
        if not self.ids:
            raise ValueError("a comparison of an empty set of images")
        a, b = self.correct(jaccard_threshold, angle_threshold)
        return Cell(float(a.mean()), float(b.mean()), int((~a & b).sum()), int((a & ~b).sum()))

    def tables(self) -> dict[str, dict[float, Cell]]:
        """The paper's Table I row and Table II column for both models, as in
        ``metric.paper_tables``: ``{"jaccard": {0.2: Cell, ...}, "angle": {30.0: Cell, ...}}``."""
        return {
            "jaccard": {j: self.cell(j, ANGLE_THRESHOLD) for j in TABLE_I_JACCARDS},
            "angle": {a: self.cell(JACCARD_THRESHOLD, a) for a in TABLE_II_ANGLES},
        }

    def to_json(self, name_a: str, name_b: str) -> dict:
        def cells(table, fmt):
            return {fmt(k): {"a": c.a, "b": c.b, "difference": c.difference, "fixed": c.fixed, "broken": c.broken,
                             "p_value": c.p_value} for k, c in table.items()}
        tables, top = self.tables(), self.cell()
        return {
            "a": name_a, "b": name_b, "images": len(self.ids),
            "accuracy": cells({"top1": top}, str)["top1"],
            "table_i_jaccard_at_30deg": cells(tables["jaccard"], lambda j: f"{j:.2f}"),
            "table_ii_angle_at_25pct": cells(tables["angle"], lambda a: f"{a:g}"),
            "fixed_by_b": self.fixed(), "broken_by_b": self.broken(), "both_wrong": self.both_wrong(),
        }

    def report(self, name_a: str, name_b: str) -> str:
        tables, top = self.tables(), self.cell()

        def rows(table) -> list[str]:
            cells = table.values()
            return [f"  {'A':<33}" + "".join(f"{100 * c.a:8.2f}" for c in cells),
                    f"  {'B':<33}" + "".join(f"{100 * c.b:8.2f}" for c in cells),
                    f"  {'B - A (points)':<33}" + "".join(f"{100 * c.difference:+8.2f}" for c in cells),
                    f"  {'fixed / broken by B':<33}" + "".join(f"{f'{c.fixed}/{c.broken}':>8}" for c in cells),
                    f"  {'sign test p':<33}" + "".join(f"{c.p_value:8.3f}" for c in cells)]

        def listed(name, ids):
            return f"{name} ({len(ids)}): {' '.join(ids) if ids else '-'}"

        return "\n".join([
            f"A: {name_a}   B: {name_b}   paired on {len(self.ids)} images",
            f"top-1 accuracy (Jaccard > 25 %, angle < 30 deg): A {100 * top.a:.2f} %   B {100 * top.b:.2f} %   "
            f"B - A {100 * top.difference:+.2f} points   "
            f"(fixed {top.fixed}, broken {top.broken}, sign test p = {top.p_value:.3g})",
            f"{'Table I  (angle < 30 deg), Jaccard >':<35}" + "".join(f"{f'{100 * j:.0f} %':>8}"
                                                                     for j in tables["jaccard"]),
            *rows(tables["jaccard"]),
            f"{'Table II (Jaccard > 25 %), angle <':<35}" + "".join(f"{f'{a:.0f} deg':>8}" for a in tables["angle"]),
            *rows(tables["angle"]),
            listed("fixed by B", self.fixed()),
            listed("broken by B", self.broken()),
            listed("both wrong", self.both_wrong()),
        ])


def markdown(comparison: Comparison, name_a: str, name_b: str, jaccard_threshold=JACCARD_THRESHOLD,
             angle_threshold=ANGLE_THRESHOLD) -> str:
    """The comparison as the tool's panel shows it: the top-1 at the given thresholds, then
    Tables I and II with both models, B - A and the sign test of each cell."""
    if not comparison.ids:
        return f"**A** {name_a} · **B** {name_b}: no labelled image scored by both yet."
    top = comparison.cell(jaccard_threshold, angle_threshold)

    def table(title: str, cells: dict) -> list[str]:
        return [f"| {title} | A % | B % | B − A | fixed / broken | p |", "|---|---|---|---|---|---|",
                *(f"| {key} | {100 * c.a:.1f} | {100 * c.b:.1f} | {100 * c.difference:+.1f} | {c.fixed} / {c.broken} "
                  f"| {c.p_value:.3g} |" for key, c in cells.items())]

    jaccards = {f"Jaccard > {100 * j:.0f} %": comparison.cell(j, angle_threshold) for j in TABLE_I_JACCARDS}
    angles = {f"angle < {a:.0f}°": comparison.cell(jaccard_threshold, a) for a in TABLE_II_ANGLES}
    return "\n".join([
        f"**A** {name_a} · **B** {name_b}, paired on {len(comparison.ids)} images",
        f"- top-1 at Jaccard > {jaccard_threshold:.2f}, angle < {angle_threshold:.0f}°: A **{100 * top.a:.1f} %**, "
        f"B **{100 * top.b:.1f} %** ({100 * top.difference:+.1f} points; fixed by B {top.fixed}, broken {top.broken}; "
        f"sign test p = {top.p_value:.3g})",
        "", *table(f"Table I (angle < {angle_threshold:.0f}°)", jaccards),
        "", *table(f"Table II (Jaccard > {jaccard_threshold:.2f})", angles),
    ])
