"""Teaching mode: the paper's mechanism on one image, with the numbers plugged in.

Pure functions over the library's own anchors, matcher, coder and loss -- the teaching panel
shows exactly what training computes, never a re-implementation of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from grasp_viz.anchors import AnchorConfig, default_angles
from grasp_viz.coder import decode, encode
from grasp_viz.geometry import angle_difference
from grasp_viz.loss import NEG_POS_RATIO, hard_negatives
from grasp_viz.matching import UNMATCHED, assign, match, match_iou

class Page(NamedTuple):
    """One walkthrough page: its title, its text and the teaching overlays it talks about."""

    title: str
    text: str
    layers: tuple[str, ...]  # of "cell", "anchors", "matched", "gt", "mined", "decoded", "iou"


WALKTHROUGH = [
    Page("1. Oriented anchors", "Every cell of the backbone's feature map (10 x 10 at 320 px input: the paper's stride, 32 px) carries k "
         "anchors, squares of one size (54 px in the paper) turned to k angles 180/k apart (Sec. IV-B). Drawn: the "
         "chosen GT's cell and its k anchors; move the k slider to turn more of them.", ("cell", "anchors")),
    Page("2. The GT's cell", "A ground-truth grasp is matched only in the cell that holds its centre: "
         "column = ceil(x / stride), row = ceil(y / stride), counted from 1 (Sec. IV-C). Pick a GT below.", ("gt", "cell")),
    Page("3. The matched anchor", "Of that cell's k anchors, the positive is the one whose angle is within 90/k of "
         "the GT's (mod 180). Every other anchor of the image is a negative. No IoU is computed.",
         ("gt", "anchors", "matched")),
    Page("4. Offsets, eq. (2)", "The network regresses the GT relative to its anchor, eq. (2): tx = (x - xa) / wa, "
         "ty = (y - ya) / ha, tw = log(w / wa), th = log(h / ha), t_theta = (theta - theta_a) / (180 / k).",
         ("gt", "matched")),
    Page("5. Imbalance and hard negatives", "With k anchors per cell, one GT gives one positive among 100 k anchors. "
         "Eqs. (3)-(5) keep the 3N negatives the classifier scores most graspable (hard negative mining), "
         "so N positives meet 3N negatives, not 100 k - N. Move the k slider to see the ratio grow.",
         ("gt", "matched", "mined")),
    Page("6. Decoding", "At test time each anchor's offsets go through the inverse of eq. (2): x = xa + tx wa, "
         "y = ya + ty ha, w = wa exp(tw), h = ha exp(th), theta = theta_a + t_theta 180 / k; the best-scoring "
         "rectangle is the top-1. Drawn: the GT and what the current model decodes at its anchor.", ("gt", "decoded")),
    Page("7. Why the angle matters", "IoU matching (refs [4]/[19]) makes a horizontal anchor positive when its "
         "Jaccard with a GT is at least 0.5. A thin grasp turned 45 deg overlaps no square anchor by half, so it "
         "gets no positive at all; the paper's rule gives one to every GT whose centre is inside the network "
         "input (unless a nearer GT takes the same anchor). The numbers for this image are below.", ("gt", "iou")),
]


def iou_text(paper: np.ndarray, iou: np.ndarray, outside: np.ndarray, size: float) -> str:
    """Page 7's numbers: which GTs each rule gives a positive, and why the paper's rule gives
    none to the others -- a centre outside the network input, or an anchor a nearer GT took.

    Args:
        paper, iou: ``(G,)`` bool, from ``iou_vs_paper``.
        outside: ``(G,)`` bool, the GT's centre lies outside the network input (no cell).
    """
    def named(mask):
        return "GT " + ", ".join(str(i) for i in np.nonzero(mask)[0]) if mask.any() else "none"

    text = (f"**IoU ≥ 0.5 with horizontal {size:.0f} px anchors** gives a positive to {int(iou.sum())} of "
            f"{len(paper)} GTs ({named(iou)}); the paper's rule to {int(paper.sum())} ({named(paper)}).")
    if (outside & ~paper).any():
        text += f" {named(outside & ~paper)}: centre outside the network input, so the paper's rule has no cell for it."
    if (~outside & ~paper).any():
        text += f" {named(~outside & ~paper)}: its anchor went to a nearer GT."
    return text


@dataclass(frozen=True)
class GTExplained:
    """One GT through the matching and eq. (2), in network-input pixels."""

    gt: np.ndarray  # (5,) in network-input pixels
    column: int  # 1-based, ceil(x / stride)
    row: int  # 1-based, ceil(y / stride)
    cell: int  # flat 0-based index row * W + col
    anchors: np.ndarray  # (k, 5) the cell's anchors
    angle_differences: np.ndarray  # (k,) |theta - theta_a| mod 180
    anchor: int  # flat index of the anchor it lands on, or UNMATCHED
    offsets: np.ndarray  # (5,) eq. (2) against that anchor
    text: str  # the numbers plugged in, markdown


def explain_gt(gt: np.ndarray, grid: tuple[int, int], config: AnchorConfig) -> GTExplained:
    """The cell, the k anchors, the matched one and the offsets of one GT, with the arithmetic."""
    gt = np.asarray(gt, float)
    s, k = config.stride, config.k
    landed = int(assign(torch.tensor(gt[None]), grid, config)[0])
    cell_t, _ = config.cell_of(torch.tensor(gt[None, :2]), grid)
    cell = int(cell_t[0])
    anchors = config.anchors(grid)[cell * k:(cell + 1) * k].double().numpy()
    diffs = angle_difference(gt[4], anchors[:, 4])
    column, row = max(math.ceil(gt[0] / s), 1), max(math.ceil(gt[1] / s), 1)
    lines = [f"GT (x, y, w, h, θ) = ({gt[0]:.1f}, {gt[1]:.1f}, {gt[2]:.1f}, {gt[3]:.1f}, {gt[4]:.1f}°) in the network input",
             f"- column = ceil({gt[0]:.1f} / {s}) = {column}, row = ceil({gt[1]:.1f} / {s}) = {row} "
             f"→ cell {cell} (0-based, row-major)"]
    if landed == UNMATCHED:
        return GTExplained(gt, column, row, cell, anchors, diffs, UNMATCHED, np.full(5, np.nan),
                           "\n".join(lines + ["- the centre is outside the grid: no anchor"]))
    a = landed - cell * k
    lines.append("- |θ − θa| mod 180 for θa = " + ", ".join(f"{t:.1f}°: {d:.1f}" for t, d in zip(anchors[:, 4], diffs))
                 + f" → anchor {a} ({anchors[a, 4]:.1f}°), within 90/k = {90 / k:.1f}°")
    t = encode(torch.tensor(anchors[a]), torch.tensor(gt), k).numpy()
    xa, ya, wa, ha, ta = anchors[a]
    lines += [
        f"- tx = ({gt[0]:.1f} − {xa:.1f}) / {wa:.0f} = {t[0]:.3f}",
        f"- ty = ({gt[1]:.1f} − {ya:.1f}) / {ha:.0f} = {t[1]:.3f}",
        f"- tw = log({gt[2]:.1f} / {wa:.0f}) = {t[2]:.3f}",
        f"- th = log({gt[3]:.1f} / {ha:.0f}) = {t[3]:.3f}",
        f"- tθ = ({gt[4]:.1f} − {ta:.1f}) / (180 / {k}) = {t[4]:.3f}",
    ]
    return GTExplained(gt, column, row, cell, anchors, diffs, landed, t, "\n".join(lines))


def decode_steps(anchor: np.ndarray, deltas: np.ndarray, k: int) -> tuple[np.ndarray, str]:
    """The inverse of eq. (2) for one anchor and the network's offsets, step by step."""
    g = decode(torch.tensor(anchor, dtype=torch.float64), torch.tensor(deltas, dtype=torch.float64), k).numpy()
    xa, ya, wa, ha, ta = anchor
    tx, ty, tw, th, tt = deltas
    text = "\n".join([
        f"- x = {xa:.1f} + {tx:.3f} · {wa:.0f} = {g[0]:.1f}",
        f"- y = {ya:.1f} + {ty:.3f} · {ha:.0f} = {g[1]:.1f}",
        f"- w = {wa:.0f} · exp({tw:.3f}) = {g[2]:.1f}",
        f"- h = {ha:.0f} · exp({th:.3f}) = {g[3]:.1f}",
        f"- θ = {ta:.1f} + {tt:.3f} · 180 / {k} = {g[4]:.1f}° (mod 180, in [−90, 90))",
    ])
    return g, text


@dataclass(frozen=True)
class MatchingStats:
    positives: int
    anchors: int
    hard_negatives: int  # 3N, as mined by the loss

    @property
    def ratio(self) -> float:
        """Negatives per positive before mining: the imbalance the paper discusses."""
        return (self.anchors - self.positives) / max(self.positives, 1)


def matching_stats(gts: np.ndarray, grid: tuple[int, int], size: float, k: int,
                   stride: int) -> tuple[MatchingStats, np.ndarray, AnchorConfig]:
    """Re-run the matching with ``k`` angles and anchors of ``size`` px on the ``grid`` of a
    network of output ``stride`` (the model's, required: a default was how a 20 x 20 grid once
    got 32 px cells); returns the counts,
    the per-anchor matches and the config (for drawing its anchors)."""
    config = AnchorConfig(stride=stride, size=size, angles=default_angles(k))
    m = match(torch.tensor(np.asarray(gts, float).reshape(-1, 5)), grid, config).numpy()
    n = int((m != UNMATCHED).sum())
    return MatchingStats(n, len(m), min(NEG_POS_RATIO * n, len(m) - n)), m, config


def mined_negatives(scores: np.ndarray, matches: np.ndarray) -> np.ndarray:
    """The 3N unmatched anchors of highest graspable score, as the loss mines them (indices)."""
    mask = hard_negatives(torch.tensor(scores)[None], torch.tensor(matches != UNMATCHED)[None])[0].numpy()
    idx = np.nonzero(mask)[0]
    return idx[np.argsort(-scores[idx])]


def iou_vs_paper(gts: np.ndarray, grid: tuple[int, int], config: AnchorConfig, threshold: float = 0.5):
    """Which GTs get a positive under each rule: the paper's (any angle, one anchor each) and
    IoU matching against horizontal anchors of the same size (one per cell).

    Returns:
        ``paper (G,)`` bool, ``iou (G,)`` bool, and the IoU rule's per-anchor matches ``(H*W,)``.
    """
    g = torch.tensor(np.asarray(gts, float).reshape(-1, 5), dtype=torch.float32)
    paper = np.zeros(len(g), bool)
    m = match(g, grid, config).numpy()
    paper[m[m != UNMATCHED]] = True
    horizontal = AnchorConfig(stride=config.stride, size=config.size, angles=(0.0,)).anchors(grid)
    mi = match_iou(g, horizontal, threshold).numpy()
    iou = np.zeros(len(g), bool)
    iou[mi[mi != UNMATCHED]] = True
    return paper, iou, mi
