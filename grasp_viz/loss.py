"""The training loss of Zhou et al. 2018, eqs. (3)-(5), with SSD-style hard negative mining.

    L = (1 / N) * ( sum_{i in pos + hard neg} CE_i  +  alpha * sum_{i in pos} smoothL1(t_i - t*_i) )

N is the number of positive anchors in the batch; the hard negatives of an image are its 3N_img
unmatched anchors with the highest graspable score (the ones the classifier gets most wrong).
The paper's literal form is used: alpha = 10 and un-normalised offsets (the co-author's code
instead divides by std and weights by 2 / (4N + 1); see docs/fcgn-reference.md, Sec. 4).

Optionally (``rank_weight`` > 0; not the paper's) a listwise ranking term is added:

    L_rank = mean over images b with a positive of  logsumexp_{j in A} s_j - logsumexp_{i in P_b} s_i

with s the logit margin (log-odds of "graspable") of every anchor of the image and P_b its
positives: the cross-entropy of "the top-1 is a positive" under a softmax over the image's
anchors. The paper's loss scores each anchor on its own; the benchmark takes one anchor per
image, and on Cornell the right grasp is among the top 3 far more often than it is the top 1
(model/README.md).

Optionally (``quality``; not the paper's) a positive's classification target is not 1 but the
Jaccard index q of its decoded box with its GT (the current model's box, not differentiated):

    CE_i = -(q_i log p_i + (1 - q_i) log(1 - p_i))   for i in pos,

so that P(graspable) tells a well-regressed candidate from a poor one in the same cell, as
IoU-aware scores do (Varifocal Loss, Zhang et al. 2021; Quality Focal Loss, Li et al. 2020; here
without their focal weights). The paper ranks by a score that knows nothing of the box it
ranks; on Cornell most top-1 failures are boxes 10-25 px beside a GT with Jaccard below 25 %.

Optionally (``nearby``; not the paper's) a positive regresses onto the nearest, in the loss, of
the GTs of its angle bin whose centres lie within a radius of its own (``nearby_targets``; its
matched GT is always one of them):

    L_reg,i = min_{g in near(i)} smoothL1(t_i - t*_{i,g})

Why try it: Cornell labels several parallel grasps along one edge, often on both sides of a
cell's centre (the two lenses of a pair of glasses, the bridge between them). ``matching.match``
gives an anchor the GT nearest its centre, which flips from one to the other as the
augmentation shifts the image; a regression trained on both can settle between them, where
nobody labelled a grasp (``causes``' "between two labels": 27 of 97 failures of three seed-2
image-wise cross-validations, model/README.md). With the minimum the anchor may commit to one labelled grasp, as
in multiple-choice learning (Guzman-Rivera et al. 2012). Measured as a fine-tune on folder 01
it raised the network's own top-1 image-wise, not object-wise, not the re-ranked one on either
split, and not on those failures.

Optionally (``std``; the co-author's code, not the paper's text) the offsets' residuals are divided
by per-term standard deviations before the smooth-L1, as Faster R-CNN's
``BBOX_NORMALIZE_STDS`` (0.1, 0.1, 0.2, 0.2 and 0.2 on his t_theta, which is in units of 90/k:
0.1 on this module's 180/k), and ``alpha`` is then his implicit weight, 2 (docs/fcgn-reference.md,
Sec. 4). smoothL1(r / s) = smoothL1_s(r) / s: the term is in its linear regime from a
residual of s (5.4 px of a 54 px anchor, where the paper's form stays quadratic up to 54 px),
and it pulls at small residuals 10-20 times harder against the classification term. Measured
as a fine-tune on folder 01 it scored no better than the paper's form (model/README.md).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from grasp_viz.anchors import AnchorConfig
from grasp_viz.coder import decode, encode
from grasp_viz.geometry import angle_difference, jaccard
from grasp_viz.matching import UNMATCHED, match
from grasp_viz.metric import is_correct

ALPHA = 10.0  # weight of the regression term (the paper's alpha)
NEG_POS_RATIO = 3  # hard negatives kept per positive (the paper's 3N)


def targets(gts: list[torch.Tensor], grid: tuple[int, int], config: AnchorConfig, near: float = 0.0,
            near_px: float = 0.0):
    """Matches and regression targets for a batch.

    Args:
        gts: B tensors ``(G_b, 5)`` of ground-truth grasps in input pixels.
        near, near_px: extra positives near bin and cell borders (``matching.match``).
    Returns:
        ``matches (B, A)`` int64 GT index or ``UNMATCHED``, and ``deltas (B, A, 5)`` float32
        offsets of the matched GT (zeros at negatives).
    """
    anchors = config.anchors(grid)  # (A, 5)
    all_matches, all_deltas = [], []
    for g in gts:
        m = match(g, grid, config, near, near_px)
        deltas = torch.zeros(len(anchors), 5)
        pos = m != UNMATCHED
        deltas[pos] = encode(anchors[pos], torch.as_tensor(g, dtype=torch.float32)[m[pos]], config.k)
        all_matches.append(m)
        all_deltas.append(deltas)
    return torch.stack(all_matches), torch.stack(all_deltas)


def nearby_targets(gts: list[torch.Tensor], matches: torch.Tensor, grid: tuple[int, int], config: AnchorConfig,
                   radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every positive anchor's regression targets for the minimum of the module docstring: the
    GTs of its image within 90/k deg of its angle (its bin, borders included) whose centres are
    within ``radius`` px of its centre, and its matched GT.

    Args:
        gts: B tensors ``(G_b, 5)``; matches: ``(B, A)`` from ``targets``.
    Returns:
        ``index (M,)`` int64 into the flattened ``(B * A)`` anchors, one entry per (positive, GT)
        pair, every positive at least once; ``deltas (M, 5)`` the pair's offsets (``encode``).
    """
    anchors = config.anchors(grid)  # (A, 5)
    indices, deltas = [], []
    for b, g in enumerate(gts):
        g = torch.as_tensor(g, dtype=torch.float32).reshape(-1, 5)
        pos = torch.nonzero(matches[b] != UNMATCHED).squeeze(1)  # (P,)
        if len(pos) == 0:
            continue
        a = anchors[pos]  # (P, 5)
        near = (torch.cdist(a[:, :2], g[:, :2]) <= radius) & (angle_difference(a[:, 4:5], g[None, :, 4]) <= 90.0 / config.k)
        near[torch.arange(len(pos)), matches[b, pos]] = True  # (P, G)
        p, gt = torch.nonzero(near, as_tuple=True)
        indices.append(b * len(anchors) + pos[p])
        deltas.append(encode(a[p], g[gt], config.k))
    if not indices:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, 5)
    return torch.cat(indices), torch.cat(deltas)


def hard_negatives(score: torch.Tensor, positive: torch.Tensor, ratio: int = NEG_POS_RATIO,
                   ignore: torch.Tensor | None = None) -> torch.Tensor:
    """Per image, the ``ratio * (its positives)`` non-positive anchors of highest score.

    Args:
        score: ``(B, A)`` graspable score (any monotone score: probability or logit margin).
        positive: ``(B, A)`` bool.
        ignore: ``(B, A)`` bool anchors never mined (``not_wrong``); the next hardest take their
            places, so the count stays ``ratio`` per positive where there are enough.
    Returns:
        ``(B, A)`` bool mask of the mined negatives.
    """
    out = positive if ignore is None else positive | ignore
    score = score.masked_fill(out, -torch.inf)
    rank = score.argsort(dim=1, descending=True).argsort(dim=1)  # (B, A): 0 = hardest
    keep = (ratio * positive.sum(dim=1, keepdim=True)).clamp(max=positive.shape[1])
    return (rank < keep) & ~out


def decoded_boxes(outputs: dict, config: AnchorConfig) -> np.ndarray:
    """``(B, A, 5)`` float32: every anchor's box as the current model decodes it (detached),
    in input pixels, for the rectangle work that ``not_wrong`` and ``box_quality`` do."""
    anchors = config.anchors(outputs["grid"]).to(outputs["deltas"].device)
    return decode(anchors, outputs["deltas"].detach(), config.k).float().cpu().numpy()


def not_wrong(outputs: dict, gts: list[torch.Tensor], config: AnchorConfig, candidates: torch.Tensor) -> torch.Tensor:
    """``(B, A)`` bool: the ``candidates`` whose box, as the current model decodes it, passes the
    rectangle metric against some GT of their image (Jaccard > 25 %, angle < 30 deg).

    A deviation from the paper, whose mining treats every unmatched anchor as a negative: on
    Cornell many of the hardest negatives are such boxes -- a positive's twin at the bin
    border, or its neighbour cell's anchor regressed onto the same grasp -- and training the
    classifier against them teaches it to rank right grasps low. Like the band between the
    positive and negative IoU thresholds of IoU-matched detectors, they are neither positive
    nor negative. ``candidates`` (e.g. the hardest few per image) keeps the polygon work small.
    """
    boxes = decoded_boxes(outputs, config)
    out = torch.zeros(candidates.shape, dtype=torch.bool)
    for b, g in enumerate(gts):
        index = torch.nonzero(candidates[b].cpu()).squeeze(1)
        if len(g) and len(index):
            out[b, index] = torch.from_numpy(is_correct(boxes[b, index.numpy()], g.cpu().numpy()))
    return out.to(candidates.device)


def box_quality(outputs: dict, gts: list[torch.Tensor], matches: torch.Tensor, config: AnchorConfig) -> torch.Tensor:
    """``(B, A)`` float32: at each positive anchor the Jaccard index of its box, as the current
    model decodes it (detached), with its matched GT; 0 at the other anchors.

    Args:
        outputs: ``FCGN.forward``'s, with ``"deltas" (B, A, 5)`` and ``"grid"``.
        gts: B tensors ``(G_b, 5)``; matches: ``(B, A)`` from ``targets``.
    """
    boxes = decoded_boxes(outputs, config)
    matches = matches.cpu()
    out = torch.zeros(matches.shape)
    for b, g in enumerate(gts):
        index = torch.nonzero(matches[b] != UNMATCHED).squeeze(1)
        if len(index):
            matched = matches[b, index].numpy()
            pair = np.zeros((len(index), len(g)), dtype=bool)
            pair[np.arange(len(index)), matched] = True  # only each box with its own GT
            out[b, index] = torch.from_numpy(jaccard(boxes[b, index.numpy()], g.cpu().numpy(), pair)[pair]).float()
    return out.to(outputs["deltas"].device)


def rank_loss(score: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """``L_rank`` of the module docstring: ``score`` ``(B, A)`` logit margins, ``positive``
    ``(B, A)`` bool; 0 (with a gradient path) when no image has a positive."""
    has = positive.any(dim=1)  # (B,)
    if not has.any():
        return score.sum() * 0.0
    score = score[has]
    picked = score.masked_fill(~positive[has], -torch.inf)
    return (score.logsumexp(dim=1) - picked.logsumexp(dim=1)).mean()


def fcgn_loss(outputs: dict, matches: torch.Tensor, target_deltas: torch.Tensor,
              ignore: torch.Tensor | None = None, rank_weight: float = 0.0,
              quality: torch.Tensor | None = None, alpha: float = ALPHA,
              std: tuple[float, ...] | None = None,
              nearby: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Eq. (3)-(5) on the network's raw outputs.

    Args:
        outputs: ``{"deltas": (B, A, 5), "logits": (B, A, 2)}`` from ``FCGN.forward``.
        matches: ``(B, A)`` from ``targets``; target_deltas: ``(B, A, 5)``.
        ignore: ``(B, A)`` bool anchors left out of the mining (``not_wrong``); ``None``: the paper's.
        rank_weight: weight of the listwise ranking term ``rank_loss`` (0: the paper's loss).
        quality: ``(B, A)`` the positives' classification targets (``box_quality``); ``None``: 1,
            the paper's.
        alpha: weight of the regression term (the paper's 10).
        std: 5 divisors of the offsets' residuals (the module docstring); ``None``: 1, the paper's.
        nearby: ``nearby_targets``'s ``(index, deltas)``: each positive regresses onto the nearest
            of its targets there; ``None``: onto ``target_deltas``, the paper's.
    Returns:
        ``{"loss", "cls", "reg", "rank"}`` scalars (``loss = cls + alpha * reg + rank_weight * rank``)
        and ``"positives"``. With no positive in the batch the loss is 0 (finite), as no
        negative is mined.
    """
    logits, deltas = outputs["logits"], outputs["deltas"]
    positive = matches != UNMATCHED  # (B, A)
    if quality is None:
        target = positive.flatten().long()
    else:  # a positive is graspable with probability q; a negative with 0, as in the paper
        q = torch.where(positive, quality, 0.0).flatten()
        target = torch.stack([1 - q, q], dim=1)
    ce = F.cross_entropy(logits.flatten(0, 1), target, reduction="none").view_as(positive)  # (B, A)
    with torch.no_grad():
        score = logits[..., 1] - logits[..., 0]  # monotone in P(graspable)
    negative = hard_negatives(score, positive, ignore=ignore)
    n = positive.sum().clamp(min=1).float()
    cls = ce[positive | negative].sum() / n
    scale = 1.0 if std is None else deltas.new_tensor(std)  # (5,)
    if nearby is None:
        reg = F.smooth_l1_loss(deltas[positive] / scale, target_deltas[positive] / scale, beta=1.0, reduction="sum") / n
    else:
        index, near = (t.to(deltas.device) for t in nearby)
        pair = F.smooth_l1_loss(deltas.flatten(0, 1)[index] / scale, near / scale, beta=1.0, reduction="none").sum(1)
        best = pair.new_zeros(positive.numel()).scatter_reduce(0, index, pair, "amin", include_self=False)  # (B * A,)
        reg = best.sum() / n  # 0 where there is no pair: at the negatives
    ignored = torch.zeros(()) if ignore is None else ignore.sum()
    rank = rank_loss(logits[..., 1] - logits[..., 0], positive) if rank_weight else torch.zeros(())
    return {"loss": cls + alpha * reg + rank_weight * rank, "cls": cls, "reg": reg, "rank": rank,
            "positives": positive.sum(), "ignored": ignored}
