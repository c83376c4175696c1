"""The browser tool's shared data state: the images, the detector and its cached results.

Every tab sees the same ``Session``; what a tab looks at lives in ``view.View``. Inference
runs once per image and model (``Session.scored``), under one lock, so that two tabs or the
background scorer never run the network twice on one image.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from grasp_viz.augment import warp_grasps
from grasp_viz.cornell import CornellFormatError, is_labelled_root, list_images, load_image, open_cornell
from grasp_viz.detector import Detector, Prediction, input_transform
from grasp_viz.geometry import angle_difference, jaccard
from grasp_viz.labels import Label, LabelStore
from grasp_viz.matching import assign, match
from grasp_viz.predictions import Predictions

@dataclass(frozen=True)
class Entry:
    """One image the tool can show; ``pos``/``neg`` are ``None`` for an unlabelled image."""

    id: str
    image_path: Path
    pos: np.ndarray | None  # (N, 5)
    neg: np.ndarray | None  # (M, 5)


def open_entries(path) -> list[Entry]:
    """A Cornell or Jacquard root (labels shown), a folder of plain images, or one image file."""
    path = Path(path)
    if path.is_dir() and is_labelled_root(path):
        return [Entry(s.id, s.image_path, s.pos, s.neg) for s in open_cornell(path)]
    images = list_images(path)
    if not images:
        raise CornellFormatError(path, None, "no images and no Cornell labels here")
    return [Entry(p.stem, p, None, None) for p in images]


@dataclass(frozen=True)
class Scored:
    """One image's predictions with everything the views derive from them (P predictions,
    A anchors of the embedded model, G GTs). For the embedded model P = A, one per anchor."""

    prediction: Prediction
    order: np.ndarray  # (P,) candidates, inside-the-input first, by score
    jaccard: np.ndarray  # (P, G) every prediction against every GT (0 columns: no labels)
    angle: np.ndarray  # (P, G) their angle differences, deg
    anchors: np.ndarray  # (A, 5) the embedded model's anchors, image pixels
    matches: np.ndarray  # (A,) the paper's matching: GT index per anchor, or UNMATCHED
    landed: np.ndarray  # (G,) the anchor each GT's centre and angle fall on, or UNMATCHED

    def correct(self, jaccard_threshold: float, angle_threshold: float) -> np.ndarray:
        """``(P,)`` bool: the rectangle metric for every prediction."""
        return ((self.jaccard > jaccard_threshold) & (self.angle < angle_threshold)).any(axis=1)

    @property
    def top1(self) -> int | None:
        """The top-1 prediction's index; ``None`` when there is none (then the image fails)."""
        return int(self.order[0]) if len(self.order) else None


def score(detector: Detector, prediction: Prediction, image_size, gts: np.ndarray | None, full_image: bool) -> Scored:
    """Compare every candidate with the GTs, and match the GTs to the embedded model's anchors."""
    gts = np.zeros((0, 5)) if gts is None else gts
    anchors = prediction.anchors
    if anchors is None:  # another detector's: the anchor layers are the embedded model's
        anchors = detector.anchor_boxes(image_size, full_image)
    # The GTs where the network sees them, for the matching (as in training).
    net_gts = torch.from_numpy(warp_grasps(gts, input_transform(image_size, full_image))).float()
    return Scored(
        prediction=prediction,
        order=prediction.order(),
        jaccard=jaccard(prediction.grasps, gts),
        angle=angle_difference(prediction.grasps[:, None, 4], gts[None, :, 4]),
        anchors=anchors,
        matches=match(net_gts, prediction.grid, detector.anchors).numpy(),
        landed=assign(net_gts, prediction.grid, detector.anchors).numpy(),
    )


def external_prediction(detector: Detector, predictions: Predictions | None, image_size, full_image: bool) -> Prediction:
    """Another detector's grasps of one image as a ``Prediction`` (none: an empty one)."""
    grasps = np.zeros((0, 5)) if predictions is None else predictions.grasps
    scores = np.zeros(0) if predictions is None else predictions.scores
    return Prediction(grasps, scores, None, None, np.ones(len(grasps), bool), detector.grid(image_size, full_image))


class Session:
    """Images, labels (with their corrections), the current detector and the caches: one
    inference per image and model, one ``Scored`` per image, model and label revision.

    Models are known by name ("shipped", "v1 (retrained)"): switching back to a model finds
    its results still cached. An image that cannot be decoded is remembered in ``failed``
    and skipped by the scorer; the rest keeps working."""

    def __init__(self, entries: list[Entry], detector: Detector, full_image: bool = False,
                 labels: LabelStore | None = None, model: str = "shipped",
                 predictions: dict[str, Predictions] | None = None):
        if not entries:
            raise ValueError("nothing to show: no images")
        self.entries = entries
        self.index_of = {e.id: i for i, e in enumerate(entries)}
        self.detector = detector
        self.model = model  # the name of the current model, keys the caches
        self.full_image = full_image
        self.labels = labels
        self.failed: dict[str, str] = {}  # id -> why its image cannot be read
        # Another detector's predictions by image file name: shown and scored instead of the
        # embedded model's, which then only gives the anchor and matching layers.
        self.external = predictions
        self._predictions: dict[tuple[str, str], Prediction] = {}
        self._cache: dict[tuple[str, str, int], Scored] = {}
        self._images: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()

    def image(self, id: str) -> np.ndarray:
        """The decoded image; an unreadable one raises ``CornellFormatError`` (once decoded,
        every time after from ``failed``)."""
        with self._lock:
            if id in self.failed:
                raise CornellFormatError(self.entries[self.index_of[id]].image_path, None, self.failed[id])
            if id not in self._images:
                try:
                    self._images[id] = load_image(self.entries[self.index_of[id]].image_path)
                except CornellFormatError as error:
                    self.failed[id] = error.message
                    raise
            return self._images[id]

    def revision(self, id: str) -> int:
        """The label revision of an image (0 without corrections or a labels store, -1 when
        its corrections file is unreadable)."""
        if self.labels is None or self.entries[self.index_of[id]].pos is None:
            return 0
        try:
            return self.labels.read(id)["revision"]
        except CornellFormatError:
            return -1

    def labels_of(self, id: str) -> tuple[list[Label], str | None]:
        """The image's corrected positives with their uids, and why they are read-only (its
        corrections file is unreadable: then the originals) or ``None``."""
        entry = self.entries[self.index_of[id]]
        originals = [] if entry.pos is None else [Label(g, "original", f"o{i}") for i, g in enumerate(entry.pos)]
        if self.labels is None or entry.pos is None:
            return originals, None
        try:
            return self.labels.labels(id), None
        except CornellFormatError as error:
            return originals, str(error)

    def entry(self, id: str, labels: list[Label] | None = None) -> Entry:
        """The image with its corrected positives (the originals if its corrections are corrupt);
        ``labels``: its ``labels_of`` when the caller has read them already, so that the
        positives are the same, in the same order, as the labels it holds."""
        entry = self.entries[self.index_of[id]]
        if self.labels is None or entry.pos is None:
            return entry
        labels = self.labels_of(id)[0] if labels is None else labels
        return replace(entry, pos=np.array([label.grasp for label in labels], float).reshape(-1, 5))

    def scored(self, id: str) -> Scored:
        """Cached results for image ``id``: inference once per model, the comparison with the
        GTs once per label revision. Raises ``CornellFormatError`` for an unreadable image."""
        with self._lock:
            key = (id, self.model, self.revision(id))
            if key not in self._cache:
                image = self.image(id)
                if (id, self.model) not in self._predictions:
                    self._predictions[(id, self.model)] = (
                        self.detector.predict(image, self.full_image) if self.external is None else external_prediction(
                            self.detector, self.external.get(self.entries[self.index_of[id]].image_path.name),
                            image.shape[:2], self.full_image))
                self._cache[key] = score(self.detector, self._predictions[(id, self.model)], image.shape[:2],
                                         self.entry(id).pos, self.full_image)
            return self._cache[key]

    def predicted(self, id: str) -> bool:
        """Whether the current model's inference of image ``id`` is done."""
        return (id, self.model) in self._predictions

    def cached(self, id: str) -> Scored | None:
        """``scored(id)`` if the image's inference with the current model is done (no network
        run), else None."""
        with self._lock:
            return self.scored(id) if (id, self.model) in self._predictions else None

    def set_detector(self, detector: Detector, name: str) -> None:
        with self._lock:
            self.detector, self.model = detector, name
