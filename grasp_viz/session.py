"""The browser tool's shared data state: the images, the detector and its cached results.

Every tab sees the same ``Session``; what a tab looks at lives in ``view.View``. Inference
runs once per image and model (``Session.scored``), under one lock, so that two tabs or the
background scorer never run the network twice on one image.

Memory stays bounded at any dataset size: images are decoded on demand and only the last
``IMAGES_IN_MEMORY`` kept; full per-image results (every candidate against every GT) only
for the last ``SCORED_IN_MEMORY`` images. What the dataset figures, filters, failure causes
and model comparisons need is a ``Result`` per image (the top-1 against the GTs, under 1 KB),
kept for every image. With a ``cache_dir`` the embedded model's predictions go to disk
(``cache.PredictionCache``) and only the last ``PREDICTIONS_IN_MEMORY`` stay in memory;
reopening the dataset then runs no network. Without one every prediction stays in memory, so
that no image is ever run twice.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from grasp_viz.augment import warp_grasps
from grasp_viz.cache import PredictionCache
from grasp_viz.causes import CONFIDENT_SCORE, Cause, failure_cause
from grasp_viz.compare import Comparison, is_predictions_file
from grasp_viz.cornell import CornellFormatError, is_labelled_root, list_images, load_image, open_cornell
from grasp_viz.detector import Detector, Prediction, input_transform
from grasp_viz.geometry import angle_difference, jaccard
from grasp_viz.labels import Label, LabelStore
from grasp_viz.matching import assign, match
from grasp_viz.metric import ANGLE_THRESHOLD, JACCARD_THRESHOLD, Overlap, overlap
from grasp_viz.predictions import Predictions, load_predictions

IMAGES_IN_MEMORY = 16  # decoded images kept: a Cornell image is 0.9 MB
SCORED_IN_MEMORY = 256  # full results kept: about 180 KB each (600 candidates against 10 GTs)
PREDICTIONS_IN_MEMORY = 256  # with a disk cache: about 80 KB each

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


@dataclass(frozen=True)
class Result:
    """One image's top-1 under one model against its GTs: all that the dataset figures,
    filters, failure causes and comparisons need, without the other candidates."""

    top1: np.ndarray | None  # (5,), None: no prediction
    score: float  # its score (NaN without a top-1)
    inside: bool  # whether it lies inside the network input
    gts: np.ndarray  # (G, 5) the positives it was compared with
    overlap: Overlap  # (1, G) its Jaccard and angle difference against each; (0, G) without a top-1
    # cause() by thresholds: a cause filter asks every image at every render (250 us each)
    _causes: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def correct(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD) -> bool:
        """The rectangle metric (an image without GTs or without a prediction fails)."""
        return bool(self.overlap.correct(jaccard_threshold, angle_threshold).any())

    def cause(self, jaccard_threshold=JACCARD_THRESHOLD, angle_threshold=ANGLE_THRESHOLD,
              confident=CONFIDENT_SCORE) -> Cause | None:
        """Why it fails (``causes.failure_cause``), ``None`` when it passes."""
        key = (jaccard_threshold, angle_threshold, confident)
        if key not in self._causes:
            self._causes[key] = failure_cause(self.top1, self.score, self.inside, self.gts, self.overlap, *key)
        return self._causes[key]


def top1_result(prediction: Prediction, gts: np.ndarray | None) -> Result:
    """The ``Result`` of a prediction against ``(G, 5)`` GTs (``None``: unlabelled, none)."""
    gts = np.zeros((0, 5)) if gts is None else gts
    order = prediction.order()
    if not len(order):
        return Result(None, float("nan"), False, gts, overlap(np.zeros((0, 5)), gts))
    top = order[0]
    grasp = prediction.grasps[top].copy()  # a copy: the prediction may be let go
    return Result(grasp, float(prediction.scores[top]), bool(prediction.inside[top]), gts, overlap(grasp, gts))


class _Recent:
    """A mapping that keeps only its ``capacity`` most recently used keys (``None``: all)."""

    def __init__(self, capacity: int | None):
        self.capacity, self._items = capacity, OrderedDict()

    def __contains__(self, key) -> bool:
        return key in self._items

    def __getitem__(self, key):
        """The value, now the most recent (``KeyError`` if absent)."""
        self._items.move_to_end(key)
        return self._items[key]

    def get(self, key):
        """``self[key]``, or ``None`` if absent."""
        return self[key] if key in self._items else None

    def put(self, key, value) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        if self.capacity is not None and len(self._items) > self.capacity:
            self._items.popitem(last=False)


class Session:
    """Images, labels (with their corrections), the current detector and the caches: one
    inference per image and model, one ``Scored`` per image, model and label revision.

    Models are known by name ("shipped", "v1 (retrained)"): switching back to a model finds
    its results still cached. An image that cannot be decoded is remembered in ``failed``
    and skipped by the scorer; the rest keeps working. ``cache_dir``: where the embedded
    model's predictions are cached on disk (``cache.default_cache_dir()`` for the tool;
    ``None``: nowhere, all kept in memory)."""

    def __init__(self, entries: list[Entry], detector: Detector, full_image: bool = False,
                 labels: LabelStore | None = None, model: str = "shipped",
                 predictions: dict[str, Predictions] | None = None, cache_dir: Path | None = None):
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
        self.cache_dir = cache_dir
        self._disk = self._disk_cache(detector)
        self._images = _Recent(IMAGES_IN_MEMORY)
        self._sizes: dict[str, tuple[int, int]] = {}  # id -> (H, W), of images predicted
        self._predictions = _Recent(None if self._disk is None else PREDICTIONS_IN_MEMORY)  # (id, model) ->
        self._scored = _Recent(SCORED_IN_MEMORY)  # (id, model, revision) -> Scored
        self._results: dict[tuple[str, str], tuple[int, Result]] = {}  # (id, model) -> (revision, Result)
        self._lock = threading.RLock()

    def _disk_cache(self, detector: Detector) -> PredictionCache | None:
        """The embedded model's disk cache; none for another detector's predictions (their
        file is one already) or without a ``cache_dir``."""
        if self.cache_dir is None or self.external is not None:
            return None
        return PredictionCache(self.cache_dir, detector, self.full_image)

    def image(self, id: str) -> np.ndarray:
        """The decoded image; an unreadable one raises ``CornellFormatError`` (once decoded,
        every time after from ``failed``)."""
        with self._lock:
            if id in self.failed:
                raise CornellFormatError(self.entries[self.index_of[id]].image_path, None, self.failed[id])
            image = self._images.get(id)
            if image is None:
                try:
                    image = load_image(self.entries[self.index_of[id]].image_path)
                except CornellFormatError as error:
                    self.failed[id] = error.message
                    raise
                self._images.put(id, image)
            return image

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

    def _prediction(self, id: str) -> Prediction:
        """The current model's prediction of image ``id``: from memory, else the disk cache,
        else the network (then cached), each image once per model."""
        key = (id, self.model)
        prediction = self._predictions.get(key)
        if prediction is None:
            path = self.entries[self.index_of[id]].image_path
            hit = None if self._disk is None else self._disk.load(path)
            if hit is not None:
                prediction, self._sizes[id] = hit
            else:
                image = self.image(id)
                self._sizes[id] = image.shape[:2]
                if self.external is not None:
                    prediction = external_prediction(self.detector, self.external.get(path.name), image.shape[:2],
                                                     self.full_image)
                else:
                    prediction = self.detector.predict(image, self.full_image)
                    if self._disk is not None:
                        self._disk.save(path, prediction, image.shape[:2])
            self._predictions.put(key, prediction)
        return prediction

    def scored(self, id: str) -> Scored:
        """Cached results for image ``id``: inference once per model, the comparison with the
        GTs once per label revision. Raises ``CornellFormatError`` for an unreadable image."""
        with self._lock:
            revision = self.revision(id)
            key = (id, self.model, revision)
            s = self._scored.get(key)
            if s is None:
                prediction, gts = self._prediction(id), self.entry(id).pos
                s = score(self.detector, prediction, self._sizes[id], gts, self.full_image)
                self._scored.put(key, s)
                self._results[(id, self.model)] = (revision, top1_result(prediction, gts))
            return s

    def result(self, id: str) -> Result:
        """The current model's top-1 of image ``id`` against its current GTs: what the
        background scorer should ask for (no full ``Scored`` is built). Raises
        ``CornellFormatError`` for an unreadable image."""
        with self._lock:
            revision = self.revision(id)
            known = self._results.get((id, self.model))
            if known is None or known[0] != revision:
                known = (revision, top1_result(self._prediction(id), self.entry(id).pos))
                self._results[(id, self.model)] = known
            return known[1]

    def results(self) -> dict[str, Result]:
        """``result(id)`` of every image the current model has predicted, by id in dataset
        order: no network run (at most a disk cache read, for an image whose labels changed)."""
        with self._lock:
            return {e.id: self.result(e.id) for e in self.entries if (e.id, self.model) in self._results}

    def predicted(self, id: str) -> bool:
        """Whether the current model's prediction of image ``id`` is done."""
        return (id, self.model) in self._results

    def cached(self, id: str) -> Scored | None:
        """``scored(id)`` if the image's prediction with the current model is done (no network
        run), else None."""
        with self._lock:
            return self.scored(id) if self.predicted(id) else None

    def set_detector(self, detector: Detector, name: str) -> None:
        with self._lock:
            self.detector, self.model = detector, name
            self._disk = self._disk_cache(detector)


def second_model(session: Session, path) -> Session:
    """Model B of a comparison (``serve --compare PATH``): a checkpoint, or another detector's
    predictions (a ``.json`` file, ``compare.is_predictions_file``), on ``session``'s images,
    labels, input and disk cache, loaded as A was (``Detector.load_like``: device, test-time
    augmentation, re-ranker choice). Score it as A is: ``result`` per image, in the background."""
    path = Path(path)
    if is_predictions_file(path):
        detector, external, name = session.detector, load_predictions(path), f"predictions {path.name}"
    else:
        detector, external, name = session.detector.load_like(path), None, path.name
    return Session(session.entries, detector, session.full_image, session.labels, name, external, session.cache_dir)


def compare_sessions(a: Session, b: Session) -> Comparison:
    """A against B on the labelled images both have scored, in dataset order: its
    ``fixed`` / ``broken`` / ``both_wrong`` lists are the comparison filters, ``tables()``
    the paired Tables I and II."""
    ra, rb = a.results(), b.results()
    ids = [e.id for e in a.entries if e.pos is not None and e.id in ra and e.id in rb]
    return Comparison(ids, [ra[id].overlap for id in ids], [rb[id].overlap for id in ids])
