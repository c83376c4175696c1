"""Grasp <-> anchor offsets, eq. (2) of Zhou et al. 2018; ``decode`` is the inverse of ``encode``.

    tx = (x - xa) / wa,   ty = (y - ya) / ha,   tw = log(w / wa),   th = log(h / ha),
    t_theta = (theta - theta_a) / (180 / k)

As in the paper, offsets are not rescaled by per-coordinate standard deviations (the
co-author's code divides by (0.1, 0.1, 0.2, 0.2, 0.2) and, at test time, adds the std where
the mean belongs; see docs/fcgn-reference.md, Sec. 6). The angle offset is taken modulo 180
deg, because a grasp equals itself turned by 180 deg: the matcher may pair theta = -90 with
the 75 deg anchor, and then theta - theta_a is 15, not -165.

Contract: ``decode(a, encode(a, g), k) == g`` up to float error, theta compared mod 180.
"""

from __future__ import annotations

import math

import torch

from grasp_viz.geometry import array_module, normalize_angle

# exp() of a wild tw/th early in training must not overflow: no grasp is over 1000 px, so
# cap the predicted scale at 1000 / 16 of the anchor (torchvision's detection clamp).
MAX_LOG_SCALE = math.log(1000.0 / 16)


def encode(anchors: torch.Tensor, grasps: torch.Tensor, k: int) -> torch.Tensor:
    """Offsets of ``grasps`` relative to ``anchors``.

    Args:
        anchors: ``(..., 5)`` anchor boxes.
        grasps: ``(..., 5)`` target grasps, same shape.
        k: number of anchor angles (the angle offset is in units of 180/k deg).
    Returns:
        ``(..., 5)`` offsets ``(tx, ty, tw, th, t_theta)``.
    """
    xa, ya, wa, ha, ta = anchors.unbind(-1)
    x, y, w, h, t = grasps.unbind(-1)
    return torch.stack([
        (x - xa) / wa,
        (y - ya) / ha,
        torch.log(w / wa),
        torch.log(h / ha),
        normalize_angle(t - ta) / (180.0 / k),
    ], -1)


def decode(anchors, deltas, k: int):
    """Grasps from offsets: the inverse of ``encode``. Tensors (training: the loss's ignore
    band) or numpy arrays (``Detector.predict``: float64 on the CPU), as ``deltas`` is.

    Args:
        anchors: ``(..., 5)``, of the same kind as ``deltas``.
        deltas: ``(..., 5)`` offsets, e.g. the network's raw regression output.
        k: number of anchor angles.
    Returns:
        ``(..., 5)`` grasps, theta in ``[-90, 90)``, a tensor or an array as ``deltas``.
    """
    xp = array_module(deltas)
    xa, ya, wa, ha, ta = (anchors[..., i] for i in range(5))
    tx, ty, tw, th, tt = (deltas[..., i] for i in range(5))
    return xp.stack([
        xa + tx * wa,
        ya + ty * ha,
        wa * xp.exp(xp.clip(tw, None, MAX_LOG_SCALE)),
        ha * xp.exp(xp.clip(th, None, MAX_LOG_SCALE)),
        normalize_angle(ta + tt * (180.0 / k)),
    ], -1)
