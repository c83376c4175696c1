"""Oriented anchor boxes (Zhou et al. 2018, Sec. IV-B).

Every cell of the backbone's H x W feature map carries k anchors: squares of one size, each
turned to one of k angles spread evenly over the 180 deg of a grasp. The paper's default
(k = 6, 54 x 54 px, stride 32) gives the angles 75, 45, 15, -15, -45, -75.

Order (used by the network's heads, the matcher and the decoder alike): **cell-major,
row-major over cells, k anchors per cell** -- anchor ``(row * W + col) * k + a``.

Cells follow the paper's ceil rule (see ``cell_of``): cell ``col`` covers the x interval
``(stride * col, stride * (col + 1)]``, so its anchors sit at its middle,
``x = stride * (col + 1/2)``, e.g. 16, 48, ..., 304 for a 320 px input.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import torch

from grasp_viz.geometry import normalize_angle


def default_angles(k: int, offset: float = 0.0) -> tuple[float, ...]:
    """k angles, 180/k apart, symmetric about 0 and in (-90, 90): the bins of width 180/k
    tile the half-turn, so every grasp angle is within 90/k of one anchor.

    ``offset`` turns them all (normalised to [-90, 90)), a deviation from the paper: with
    ``90 / k`` (15 for k = 6: -90, 60, 30, 0, -30, -60) the commonest Cornell angles, 0 and 90,
    sit at bin centres instead of on the borders between two anchors."""
    return tuple(normalize_angle(90.0 - 180.0 / k * (i + 0.5) + offset) for i in range(k))


@dataclass(frozen=True)
class AnchorConfig:
    """The anchor layout; stored in every checkpoint so decoding never guesses it."""

    stride: int = 32  # backbone output stride: 320 px -> 10 x 10 cells
    size: float = 54.0  # anchor side in px (the paper's 54 x 54)
    angles: tuple[float, ...] = field(default_factory=lambda: default_angles(6))

    @property
    def k(self) -> int:
        return len(self.angles)

    def anchors(self, grid: tuple[int, int]) -> torch.Tensor:
        """All anchors of an ``H x W`` grid.

        Returns:
            ``(H * W * k, 5)`` float32 ``(x, y, w, h, theta)``, in the documented order: a copy
            of a table built once per config and grid (``predict`` asks for it twice an image;
            building it, a dozen small tensor operations, took 0.2 ms on this project's CPU).
        """
        return self._table(tuple(grid)).clone()

    @functools.lru_cache(maxsize=32)  # a config is frozen and hashable: a key like the grid
    def _table(self, grid: tuple[int, int]) -> torch.Tensor:
        h, w = grid
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")  # (H, W)
        centres = (torch.stack([xs, ys], -1).reshape(-1, 1, 2) + 0.5) * self.stride  # (HW, 1, 2)
        centres = centres.expand(-1, self.k, 2)  # (HW, k, 2)
        sizes = torch.full((h * w, self.k, 2), float(self.size))
        angles = torch.tensor(self.angles).expand(h * w, self.k)[..., None]  # (HW, k, 1)
        return torch.cat([centres, sizes, angles], -1).reshape(-1, 5).float()

    def cell_of(self, xy: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's ceil rule: the 0-based cell of a point is ``ceil(x / stride) - 1``.

        A point on a border between two cells (x = 32) goes to the cell on its left (or above);
        x = 0 goes to cell 0. Points outside ``[0, W * stride] x [0, H * stride]`` get no cell.

        Args:
            xy: ``(N, 2)`` points in input pixels.
        Returns:
            ``(N,)`` int64 flat cell index ``row * W + col`` and ``(N,)`` bool "inside".
        """
        h, w = grid
        col = (torch.ceil(xy[:, 0] / self.stride) - 1).clamp(min=0).long()
        row = (torch.ceil(xy[:, 1] / self.stride) - 1).clamp(min=0).long()
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (col < w) & (row < h)
        return row * w + col, inside
