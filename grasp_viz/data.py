"""Training and evaluation samples as tensors: images decoded once, augmented online.

An ``Item`` is one labelled image in its own pixels plus ``scale``, the network pixels per
source pixel (1 for Cornell's 640 x 480 images, 1/0.7 for the 224 x 224 crops). Training
samples go through ``augment.augment`` (a fresh random transform each time); evaluation
samples through the fixed centre crop.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch

from grasp_viz.augment import MAX_ANGLE, MAX_SHIFT, OUT_SIZE, augment, center_crop
from grasp_viz.cornell import CornellDataset


@dataclass(frozen=True)
class Item:
    id: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    grasps: np.ndarray  # (N, 5) positive grasps in image pixels
    scale: float = 1.0  # network pixels per image pixel


def cornell_items(dataset: CornellDataset, ids: list[str], labels=None) -> list[Item]:
    """Decode the images of ``ids`` once (a Cornell image is 0.9 MB as uint8); with a
    ``labels.LabelStore``, their positives are the corrected ones."""
    return [Item(id, dataset.load_image(id), labels.corrected(id) if labels else dataset[id].pos) for id in ids]


def image_hash(image: np.ndarray) -> str:
    """A fingerprint of an image's pixels and size: the same image under another path or name
    has the same one, so a checkpoint can say which images it was trained on (``trained_on``)."""
    return hashlib.sha1(str(image.shape).encode() + np.ascontiguousarray(image).tobytes()).hexdigest()[:16]


def trained_count(trained_on, images) -> int:
    """How many of ``images`` (``(H, W, 3)`` arrays) a checkpoint's ``trained_on`` lists: by
    their pixels, so another path or copy of a training image is still one."""
    trained = set(trained_on)
    return sum(image_hash(image) in trained for image in images)


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """``(..., H, W, 3)`` uint8 -> ``(..., 3, H, W)`` float32 in [0, 1], the network's input.

    The result keeps the bytes' order: a batch ``(B, H, W, 3)`` comes out channels-last, the
    layout ``Detector`` runs in, with no copy to convert it.
    """
    return torch.from_numpy(np.ascontiguousarray(images)).movedim(-1, -3).float().div_(255)


class GraspDataset(torch.utils.data.Dataset):
    """``(image (3, 320, 320), grasps (M, 5))`` pairs in network pixels.

    With ``train=True`` every access draws a new augmentation from one seeded generator, so
    a run is reproducible with ``num_workers=0`` (the default here: 2 cores are better
    spent on the network than on worker processes).
    """

    def __init__(self, items: list[Item], train: bool, seed: int = 0, max_shift=MAX_SHIFT, max_angle=MAX_ANGLE):
        self.items, self.train = items, train
        self.rng = np.random.default_rng(seed)
        self.max_shift, self.max_angle = max_shift, max_angle

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        item = self.items[i]
        if self.train:
            image, grasps, _ = augment(item.image, item.grasps, self.rng, item.scale, OUT_SIZE,
                                      self.max_shift, self.max_angle)
        else:
            image, grasps, _, _ = center_crop(item.image, item.grasps, item.scale, OUT_SIZE)
        return to_tensor(image), torch.from_numpy(grasps).float()


def collate(batch):
    """Stack images; keep the variable-length GT tensors as a list."""
    images, grasps = zip(*batch)
    return torch.stack(images), list(grasps)
