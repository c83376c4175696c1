"""The paper's matching strategy (Zhou et al. 2018, Sec. IV-C), and IoU matching to compare.

An anchor is positive for a ground-truth grasp when (1) the GT centre lies in the anchor's
grid cell (ceil rule, ``AnchorConfig.cell_of``) and (2) the angles differ by less than 90/k
(mod 180). The k bins of width 180/k tile the half-turn, so every GT lands on exactly one
anchor: the nearest in angle. A GT exactly on a bin border (0, +-30, +-60, -90 for k = 6)
is 90/k from two anchors; it goes to the earlier anchor in the order of ``angles`` (e.g.
theta = 0 -> the 15 deg anchor), rather than to none, which a literal "<" would give.

Several GTs can land on one anchor (Cornell often labels nearby, parallel grasps). The
anchor then takes the GT whose centre is nearest its own (ties: the lower GT index); it
never regresses to an average of GTs (the co-author's code averages, which yields a grasp
nobody labelled).

Extra positives (``near`` > 0, not the paper's): a GT within ``near`` degrees of its bin's border
is also positive for the anchor across that border, in the same cell. 52 % of folder 01's GTs
lie within 10 deg of 0 or 90, the borders of the paper's k = 6 bins, so the commonest grasps
were a positive on one anchor and a hard negative on its twin. Likewise (``near_px`` > 0) a GT
centre within ``near_px`` pixels of its cell's border also matches the anchor of its bin in the
cell across that border (the diagonal cell too, near a corner): a centre d px from the border
is 16 + d px from that anchor's centre and 16 - d from its own (stride 32), so both see nearly
the same pixels, and the paper's mining would train the one as a hard negative of the other.
A second match never takes an anchor from a GT whose own anchor it is.
"""

from __future__ import annotations

import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.geometry import angle_difference, jaccard

UNMATCHED = -1  # anchor: no GT (a negative); GT: centre outside the grid


def assign(gts: torch.Tensor, grid: tuple[int, int], config: AnchorConfig) -> torch.Tensor:
    """The one anchor that each GT lands on.

    Args:
        gts: ``(G, 5)`` ground-truth grasps in input pixels.
    Returns:
        ``(G,)`` int64 anchor index, or ``UNMATCHED`` when the centre is outside the grid.
    """
    gts = torch.as_tensor(gts, dtype=torch.float32).reshape(-1, 5)
    cell, inside = config.cell_of(gts[:, :2], grid)
    angles = torch.tensor(config.angles)
    # argmin returns the first minimum: the documented tie rule on bin borders.
    bin_ = angle_difference(gts[:, 4:5], angles[None, :]).argmin(dim=1)  # (G,)
    anchor = cell * config.k + bin_
    return torch.where(inside, anchor, torch.full_like(anchor, UNMATCHED))


def match(gts: torch.Tensor, grid: tuple[int, int], config: AnchorConfig, near: float = 0.0,
          near_px: float = 0.0) -> torch.Tensor:
    """Per anchor, the index of the GT it is positive for.

    Args:
        gts: ``(G, 5)`` ground-truth grasps in input pixels.
        grid: ``(H, W)`` feature-map size.
        near: degrees; a GT that close to its bin's border also matches the neighbouring bin.
        near_px: pixels; a GT centre that close to its cell's border also matches the
            neighbouring cell's anchor of its bin.
    Returns:
        ``(H * W * k,)`` int64: a GT index, or ``UNMATCHED`` for negatives.
    """
    gts = torch.as_tensor(gts, dtype=torch.float32).reshape(-1, 5)
    anchors = config.anchors(grid)
    matches = torch.full((len(anchors),), UNMATCHED, dtype=torch.long)
    anchor = assign(gts, grid, config)
    gt = torch.nonzero(anchor != UNMATCHED).squeeze(1)  # (P,)
    if len(gt) == 0:
        return matches
    own = anchor[gt]
    pairs = [(gt, own)]  # (GT, anchor) candidates: own anchors first, then second matches
    if near > 0:
        # The anchor across the nearer border is the second nearest in angle: 180/k - d away
        # when the own anchor is d away, and the border is 90/k - d away.
        diff = angle_difference(gts[gt, 4:5], torch.tensor(config.angles)[None, :])  # (P, k)
        bin_ = (own % config.k)[:, None]
        other = diff.scatter(1, bin_, torch.inf).argmin(dim=1)  # (P,)
        close = 90.0 / config.k - diff.gather(1, bin_)[:, 0] < near
        pairs.append((gt[close], own[close] - bin_[close, 0] + other[close]))
    if near_px > 0:
        # Cell col covers (stride * col, stride * (col + 1)] (the ceil rule): step -1 / +1 when
        # the centre is within near_px of its left / right border, likewise for rows.
        h, w = grid
        cell, bin_ = own // config.k, own % config.k
        row, col = cell // w, cell % w
        steps = []
        for index, xy in ((col, gts[gt, 0]), (row, gts[gt, 1])):
            lo, hi = xy - config.stride * index, config.stride * (index + 1) - xy
            steps.append(torch.where(lo < near_px, -1, torch.where(hi < near_px, 1, 0)))
        dc, dr = steps
        for c, r, moved in ((col + dc, row, dc != 0), (col, row + dr, dr != 0),
                            (col + dc, row + dr, (dc != 0) & (dr != 0))):  # across x, across y, the corner
            ok = moved & (c >= 0) & (c < w) & (r >= 0) & (r < h)
            pairs.append((gt[ok], ((r * w + c) * config.k + bin_)[ok]))
    second = torch.cat([torch.full((len(g),), i > 0) for i, (g, _) in enumerate(pairs)])
    gt, anchor = torch.cat([g for g, _ in pairs]), torch.cat([a for _, a in pairs])
    dist = (gts[gt, :2] - anchors[anchor, :2]).pow(2).sum(1)
    # Nearest centre first, own anchors before second matches, then group by anchor (all sorts
    # stable): the first GT of each anchor's group wins.
    order = torch.argsort(dist, stable=True)
    order = order[torch.argsort(second[order].long(), stable=True)]
    order = order[torch.argsort(anchor[order], stable=True)]
    anchor, gt = anchor[order], gt[order]
    first = torch.ones_like(anchor, dtype=torch.bool)
    first[1:] = anchor[1:] != anchor[:-1]
    matches[anchor[first]] = gt[first]
    return matches


def match_iou(gts: torch.Tensor, anchors: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """IoU matching as in refs [4]/[19] of the paper, for comparison: an anchor is positive
    for the GT it overlaps most when that rotated Jaccard index is at least ``threshold``.

    Args:
        gts: ``(G, 5)``; anchors: ``(A, 5)``.
    Returns:
        ``(A,)`` int64 GT index or ``UNMATCHED``.
    """
    iou = torch.from_numpy(jaccard(anchors, gts))  # (A, G)
    if iou.shape[1] == 0:
        return torch.full((len(anchors),), UNMATCHED, dtype=torch.long)
    best, gt = iou.max(dim=1)
    return torch.where(best >= threshold, gt, torch.full_like(gt, UNMATCHED))
