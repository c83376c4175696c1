"""A second stage that scores each of the best candidates from its own pixels (not the paper's; issue 12).

Why: FCGN's score belongs to an anchor -- its cell and its angle bin (Sec. III-C, the matching)
-- not to the box that eq. (2)'s offsets move up to ~27 px away from it: nothing in training
tells the score whether the regressed box sits where a label would. Most failures of the
cross-validation are such boxes, on the object and 12-22 px off every label (model card). The
verifier looks at the pixels around a box, turned to the box's angle, with the box itself drawn in
a fourth channel, and says whether the box passes the benchmark's rule; among the ``PICK`` best
candidates (after the re-ranker, ``rerank.py``) the one it scores highest becomes the top-1.

It is fitted per checkpoint (``grasp-viz train``, at its end, beside the re-ranker) on the
training images only: boxes jittered around their labels and the detector's own best
candidates there, each labelled by the benchmark's rule (``metric.is_correct``).

    net = fit_on(detector, items)                        # VerifierNet, stored in the checkpoint
    order = verified(prediction, image, [net], order)    # Detector.predict: Prediction.ranked

A lever measured by ``grasp-viz cv-rerank --verifier-crops DIR --pick K --rerank-weight B`` (model
card; not what ``predict`` runs): a second net fitted the same way but starting from a fit on the
augmented crops' labels (``fit_crops``), the mean of the two nets' logits, plus ``B`` times the
re-ranker's logit, picking among the ``K`` best.

Patch frame: ``x`` along the box's opening direction ``u``, ``y`` along its jaw direction ``v``
(``geometry``'s convention), ``SPAN`` image pixels resampled to ``PATCH`` patch pixels, the
box's centre at the patch centre (between pixels 23 and 24 of 0-47). Worked example: the box
``(120, 120, 40, 8, 0)`` fills the middle 20 x 4 pixels of channel 3 (40 / 2 by 8 / 2), and
patch column 28 samples the image at ``x = 120 + (28 - 23.5) * 2 = 129``; turned to 90 deg
(``u`` up on screen), the same column samples ``y = 111`` at ``x = 120``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch import nn

from grasp_viz.augment import OUT_SIZE, center_transform, warp_grasps, warp_image
from grasp_viz.geometry import directions, normalize_angle
from grasp_viz.metric import is_correct

PATCH = 48  # patch pixels per side
SPAN = 96.0  # image pixels the patch covers: a box (median opening 32 px) and its surroundings
PICK = 3  # the verifier reorders the best 3 (the right grasp is among them for ~97 %)
FIT_CANDIDATES = 10  # the detector's best candidates per training image among the fitting boxes
JITTERED = 100  # boxes jittered around the labels per training image
CROP_JITTERED = 20  # boxes jittered around the labels per crop, for fit_crops (2,296 crops: 45,920 boxes)
SHIFT_PX, TURN_DEG, LOG_SCALE = 25.0, 35.0, 0.3  # the jitter: uniform shift and turn, normal log-size
EPOCHS, BATCH, LR, WEIGHT_DECAY = 10, 128, 2e-3, 1e-4


def patches(image: np.ndarray, grasps: np.ndarray) -> np.ndarray:
    """The verifier's input for boxes of one image (module docstring: the patch frame).

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        grasps: ``(N, 5)`` in its pixels.
    Returns:
        ``(N, 4, PATCH, PATCH)`` float32: RGB / 255 - 0.5 (pixels beyond the image repeat its
        border) and the box, +0.5 inside and -0.5 outside; in channels-last memory (a view of
        ``(N, PATCH, PATCH, 4)``, as ``cv2`` writes pixels and the inference copy runs fastest).
    """
    grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
    out = np.empty((len(grasps), PATCH, PATCH, 4), np.float32).transpose(0, 3, 1, 2)
    scale = SPAN / PATCH  # image pixels per patch pixel
    offsets = (np.arange(PATCH) - (PATCH - 1) / 2) * scale  # patch pixel centres, image pixels from the box centre
    for n, ((x, y, w, h, _), u, v) in enumerate(zip(grasps, *directions(grasps))):
        origin = np.array([x, y]) - (PATCH - 1) / 2 * scale * (u + v)  # patch pixel (0, 0)
        to_image = np.column_stack([scale * u, scale * v, origin])  # patch (col, row, 1) -> image (x, y)
        rgb = cv2.warpAffine(image, to_image, (PATCH, PATCH), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE)
        out[n, :3] = rgb.transpose(2, 0, 1) / np.float32(255) - np.float32(0.5)  # (P, P, 3) into (P, P, 4) memory
        out[n, 3] = ((np.abs(offsets)[None, :] <= w / 2) & (np.abs(offsets)[:, None] <= h / 2)) - np.float32(0.5)
    return out


def jitter(gts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 5)`` boxes near the labels ``gts (G, 5)``: each a random label shifted by up to
    ``SHIFT_PX`` along its own ``u`` and ``v``, turned by up to ``TURN_DEG``, its ``w`` and ``h``
    scaled by ``exp(N(0, LOG_SCALE))`` each. About a quarter pass the benchmark's rule against
    a lone label of 30 x 20 px; among Cornell's denser labels, with the detector's candidates,
    47-50 % of the fitting boxes do (the cross-validation's folds)."""
    boxes = np.asarray(gts, np.float64)[rng.integers(len(gts), size=n)]
    t = np.radians(boxes[:, 4])
    along_u, along_v = rng.uniform(-SHIFT_PX, SHIFT_PX, (2, n))
    boxes[:, 0] += along_u * np.cos(t) + along_v * np.sin(t)
    boxes[:, 1] += -along_u * np.sin(t) + along_v * np.cos(t)
    boxes[:, 2:4] *= np.exp(rng.normal(0.0, LOG_SCALE, (n, 2)))
    boxes[:, 4] = normalize_angle(boxes[:, 4] + rng.uniform(-TURN_DEG, TURN_DEG, n))
    return boxes


class VerifierNet(nn.Module):
    """Four 3x3 convolution blocks (batch norm, ReLU, 2x2 max pooling; 48 -> 3 px), a global
    mean and a linear layer: ``(N, 4, PATCH, PATCH)`` -> ``(N,)`` logits of passing the rule."""

    def __init__(self):
        super().__init__()
        widths = (4, 16, 32, 64, 64)
        self.blocks = nn.Sequential(*[
            nn.Sequential(nn.Conv2d(a, b, 3, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(), nn.MaxPool2d(2))
            for a, b in zip(widths, widths[1:])])
        self.head = nn.Linear(widths[-1], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.blocks(x).mean((2, 3)))[:, 0]


def fit(x: np.ndarray, y: np.ndarray, seed: int = 0, start: dict | None = None) -> VerifierNet:
    """Train a ``VerifierNet`` on patches ``x (N, 4, PATCH, PATCH)`` and labels ``y (N,)`` bool:
    binary cross-entropy, AdamW with a one-cycle learning rate, ``EPOCHS`` passes, each batch
    flipped along either patch axis at random (a box mirrored, or turned by 180 deg, is the same
    grasp of the mirrored or turned scene), from ``start`` (a net's state dict, ``fit_crops``'s)
    or from random weights. Deterministic for a seed and a thread count; the caller's random
    state is left as it was. Returns the net in eval mode, on the CPU."""
    if len(x) != len(y) or not len(x):
        raise ValueError(f"expected patches with one label each, got {len(x)} and {len(y)}")
    # channels-last: about 0.6x the time of a pass in the default layout (max pooling, mostly)
    x = torch.from_numpy(np.asarray(x, np.float32)).contiguous(memory_format=torch.channels_last)
    y = torch.from_numpy(np.asarray(y, np.float32))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = VerifierNet()
        if start is not None:
            net.load_state_dict(start)
        net = net.to(memory_format=torch.channels_last)
        optimizer = torch.optim.AdamW(net.parameters(), LR, weight_decay=WEIGHT_DECAY)
        per_epoch = math.ceil(len(x) / BATCH)
        schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, LR, total_steps=EPOCHS * per_epoch)
        net.train()
        for _ in range(EPOCHS):
            order = torch.randperm(len(x))
            for i in range(per_epoch):
                batch = order[i * BATCH:(i + 1) * BATCH]
                flips = [axis for axis in (2, 3) if torch.rand(()) < 0.5]
                patch = x[batch].flip(flips) if flips else x[batch]
                loss = nn.functional.binary_cross_entropy_with_logits(net(patch), y[batch])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                schedule.step()
    return net.eval()


def fitting_set(detector, items, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """What ``fit_on`` fits on, ``(N, 4, PATCH, PATCH)`` patches and ``(N,)`` labels: per item
    (``data.Item``: an image and its GTs), ``JITTERED`` boxes jittered around its GTs and
    ``detector``'s ``FIT_CANDIDATES`` best on its centre crop, labelled by the benchmark's rule
    against its GTs; ``None`` without an item that has a GT."""
    rng = np.random.default_rng(seed)
    x, y = [], []
    for item in items:
        if not len(item.grasps):
            continue
        prediction = detector.predict(item.image)
        boxes = np.concatenate([jitter(item.grasps, JITTERED, rng),
                                prediction.grasps[prediction.score_order()[:FIT_CANDIDATES]]])
        x.append(patches(item.image, boxes))
        y.append(is_correct(boxes, item.grasps))
    return (np.concatenate(x), np.concatenate(y)) if x else None


def fit_on(detector, items, seed: int = 0) -> VerifierNet | None:
    """A verifier for ``detector`` (a ``detector.Detector``) fitted on ``items``' fitting set
    (``fitting_set``); ``None`` without an item that has a GT."""
    fitting = fitting_set(detector, items, seed)
    return fit(*fitting, seed) if fitting is not None else None


def at_cornell_scale(item) -> tuple[np.ndarray, np.ndarray]:
    """A crop (``crops.crop_items``'s ``data.Item``, ``scale`` 1 / 0.7) as training sees it: the
    ``(320, 320, 3)`` image (``augment.center_transform``: 224 px resized to 320) and all its
    labels ``(N, 5)`` moved with it (x, y, w and h scaled; theta as it was)."""
    matrix = center_transform(item.image.shape[:2], OUT_SIZE, item.scale)
    return warp_image(item.image, matrix, OUT_SIZE), warp_grasps(item.grasps, matrix)


def crop_fitting_set(crops, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """What ``fit_crops`` fits on, as ``fitting_set`` for ``fit_on``: per crop (``crops.crop_items``)
    at Cornell's pixel size (``at_cornell_scale``), ``CROP_JITTERED`` boxes jittered around its
    labels, labelled by the benchmark's rule against them (no detector's candidates: the start is
    shared by every detector); ``None`` without a crop that has a label."""
    rng = np.random.default_rng(seed)
    x, y = [], []
    for item in crops:
        if not len(item.grasps):
            continue
        image, gts = at_cornell_scale(item)
        boxes = jitter(gts, CROP_JITTERED, rng)
        x.append(patches(image, boxes))
        y.append(is_correct(boxes, gts))
    return (np.concatenate(x), np.concatenate(y)) if x else None


def fit_crops(crops, seed: int = 0) -> VerifierNet | None:
    """A start for ``fit`` (``start=``; ``grasp-viz cv-rerank --verifier-crops``), fitted on the
    crops' fitting set (``crop_fitting_set``); ``None`` without a crop that has a label. Why: 72-120
    training images are few for a net that must judge boxes on objects it has not seen; the crops
    are 604 other Cornell images."""
    fitting = crop_fitting_set(crops, seed)
    return fit(*fitting, seed) if fitting is not None else None


@torch.inference_mode()
def verified(prediction, image: np.ndarray, nets, order: np.ndarray, pick: int = PICK,
             prior: np.ndarray | None = None, weight: float = 0.0) -> np.ndarray:
    """``order`` (candidate indices of a ``detector.Prediction``, best first) with its first
    ``pick`` sorted by the mean of ``nets``' logits, best first (ties keep ``order``); the rest as
    they were. ``nets``: ``VerifierNet``s or their inference copies (``Detector.verifier_net``).
    ``prior``: scores of ``order``'s first candidates (the re-ranker's logits, ``rerank.scored``),
    added times ``weight`` to the nets' mean; ``predict`` runs one net, ``PICK`` and no prior."""
    head = np.asarray(order[:pick])
    if len(head) < 2:
        return np.asarray(order)
    x = torch.from_numpy(patches(image, prediction.grasps[head]))
    logits = np.mean([net(x).numpy() for net in nets], axis=0)
    if weight:
        logits = logits + weight * np.asarray(prior[:len(head)], np.float64)
    return np.concatenate([head[np.argsort(-logits, kind="stable")], order[pick:]])


def from_state(state, where) -> VerifierNet:
    """A checkpoint's ``verifier`` (a state dict of tensors) as a net in eval mode; anything
    else is a ValueError naming ``where``."""
    net = VerifierNet()
    if not isinstance(state, dict) or not all(isinstance(value, torch.Tensor) for value in state.values()):
        raise ValueError(f"{where} has a verifier that is not a dict of tensors")
    try:
        net.load_state_dict(state)
    except RuntimeError as error:
        raise ValueError(f"{where} has a verifier of another shape than this grasp-viz builds "
                         f"({str(error).splitlines()[0]})") from error
    if not all(torch.isfinite(value).all() for value in state.values() if value.is_floating_point()):
        raise ValueError(f"{where} has a verifier with non-finite (NaN/inf) weights")
    return net.eval()
