"""On-disk cache of the embedded model's predictions: reopening a dataset runs no network.

One file per image, model and input (``PredictionCache``)::

    <directory>/v<VERSION>-<grasp-viz version>/<model hash>-<crop|full>-<cpu|cuda>[-tta]/<image key>.npz

* ``model_hash``: SHA-256 of the architecture, the anchors, every weight and the re-ranker and
  verifier applied (``Detector.reranker``, ``Detector.verifier``), so a retrained checkpoint saved under an old name gets a
  folder of its own, and so does a model loaded with ``rerank=False``; test-time augmentation
  (``Detector.tta``) scores differently, so it has a folder of its own too;
* ``image_key``: SHA-256 of the image file's resolved path, inode, size and modification
  time -- an image rewritten in place gets a new key, and a lookup decodes nothing;
* the input the network sees (the centre crop or the full image) and the device kind
  (CPU and CUDA kernels round differently: a hit gives exactly what a fresh run here gives);
* grasp-viz's version, since ``Detector.predict`` may change between releases (not between
  edits of a checkout: clear the folder after changing the decoding).

Only the prediction is stored, never a comparison with the labels: the Jaccard, angle and
matching against the GTs are recomputed from it for each labels revision, so a correction
never meets a stale score, nor costs an inference.

A file holds ``grasps (A, 5)``, ``scores (A,)`` and ``deltas (A, 5)`` float64 (as the
prediction has them: a hit is bit for bit a fresh run), ``inside (A,)`` bool, ``ranked (K,)``
int64 the re-ranker's order (``Prediction.ranked``; ``(0,)`` where none applies), ``grid (2,)``
and ``image_size (2,)`` ``(H, W)``, and ``meta``, a JSON string of the key it was written
under. The anchors are the model's own (``Detector.anchor_boxes``), not stored. Writes go
to a temporary file in the same folder, then ``os.replace``: a reader sees the old file or
the new one, never half of one. A file that does not load or check -- truncated, foreign,
written under another key, wrong shapes, non-finite -- is logged as a warning and ignored,
and the next save replaces it: nothing from the cache is used unchecked.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import uuid
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from grasp_viz import __version__
from grasp_viz.detector import Detector, Prediction
from grasp_viz.rerank import K

log = logging.getLogger(__name__)

# Of the file format and of predict's arithmetic; a new one starts a new folder. 2: predict runs
# the network with its batch norms folded (network.fused), which rounds differently from 1;
# 3: a file holds the re-ranker's order; 4: predict decodes in float64 (detector.decode_outputs),
# which rounds grasps differently from 3's float32.
VERSION = 4


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/grasp-viz/predictions`` (``~/.cache`` by default)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "grasp-viz" / "predictions"


def model_hash(detector: Detector) -> str:
    """SHA-256 (hex) of a detector's backbone, anchor config, re-ranker, weights and verifier's
    weights (in state-dict order)."""
    h = hashlib.sha256()
    reranker = None if detector.reranker is None else detector.reranker.to_json()
    h.update(json.dumps({"backbone": detector.model.backbone_name, "k": detector.model.k,
                         "anchors": asdict(detector.anchors), "reranker": reranker}, sort_keys=True).encode())
    verifier = {} if detector.verifier is None else {f"verifier.{name}": value
                                                      for name, value in detector.verifier.state_dict().items()}
    for name, value in {**detector.model.state_dict(), **verifier}.items():
        value = value.detach().cpu().contiguous()
        h.update(f"{name} {value.dtype} {tuple(value.shape)}".encode())
        h.update(value.reshape(-1).numpy().tobytes())
    return h.hexdigest()


def image_key(image_path) -> str:
    """SHA-256 (hex) of an image file's identity: resolved path, inode, size, mtime (ns)."""
    path = Path(image_path).resolve()
    st = path.stat()
    return hashlib.sha256(f"{path}\0{st.st_ino}\0{st.st_size}\0{st.st_mtime_ns}".encode()).hexdigest()


class PredictionCache:
    """One model's cached predictions (see the module docstring) under ``directory``."""

    def __init__(self, directory, detector: Detector, full_image: bool):
        self.detector, self.full_image = detector, full_image
        self.model = model_hash(detector)
        device = next(detector.model.parameters()).device.type
        name = f"{self.model[:32]}-{'full' if full_image else 'crop'}-{device}{'-tta' if detector.tta else ''}"
        self.folder = Path(directory) / f"v{VERSION}-{__version__}" / name
        self._meta = {"version": VERSION, "grasp_viz": __version__, "model": self.model,
                      "input": "full" if full_image else "crop", "device": device, "tta": detector.tta}
        self._save_failed = False
        self._ranks = detector.ranked_input(full_image)  # whether its predictions have a re-ranked order

    def _where(self, image_path) -> tuple[Path, dict]:
        """The file of an image's prediction, and the key it must have been written under."""
        key = image_key(image_path)
        return self.folder / f"{key[:40]}.npz", {**self._meta, "image": key}

    def load(self, image_path) -> tuple[Prediction, tuple[int, int]] | None:
        """The cached prediction of an image and the image's ``(H, W)``, or ``None``: absent,
        the image file gone (its decoding will say why), or bad (then logged)."""
        try:
            path, meta = self._where(image_path)
        except OSError:
            return None
        if not path.exists():
            return None
        try:
            return self._read(path, meta)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            log.warning("ignoring the bad prediction cache file %s (%s); it will be rebuilt", path, error)
            return None

    def _read(self, path: Path, meta: dict) -> tuple[Prediction, tuple[int, int]]:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in ("meta", "grasps", "scores", "deltas", "inside", "ranked", "grid",
                                                 "image_size")}
        found = json.loads(str(arrays["meta"]))
        if found != meta:
            raise ValueError(f"written under another key: {found}")
        grid, size = arrays["grid"], arrays["image_size"]
        if any(v.shape != (2,) or v.dtype.kind != "i" or (v <= 0).any() for v in (grid, size)):
            raise ValueError("grid and image_size must be two positive whole numbers each")
        grid, size = tuple(int(v) for v in grid), tuple(int(v) for v in size)
        if grid != self.detector.grid(size, self.full_image):
            raise ValueError(f"grid {grid} is not this model's for a {size[1]}x{size[0]} image")
        a = grid[0] * grid[1] * self.detector.anchors.k
        expected = {"grasps": ((a, 5), np.float64), "scores": ((a,), np.float64), "deltas": ((a, 5), np.float64),
                    "inside": ((a,), np.bool_)}
        for key, (shape, dtype) in expected.items():
            if arrays[key].shape != shape or arrays[key].dtype != dtype:
                raise ValueError(f"{key} is {arrays[key].dtype} {arrays[key].shape}, "
                                 f"expected {np.dtype(dtype)} {shape}")
        if not all(np.isfinite(arrays[key]).all() for key in ("grasps", "scores", "deltas")):
            raise ValueError("non-finite values")
        if ((arrays["scores"] < 0) | (arrays["scores"] > 1)).any():
            raise ValueError("scores outside [0, 1]")
        ranked = arrays["ranked"]
        count = len(ranked) if ranked.ndim == 1 else -1
        if ranked.dtype != np.int64 or not (0 < count <= K if self._ranks else count == 0) \
                or ((ranked < 0) | (ranked >= a)).any() or len(np.unique(ranked)) != ranked.size:
            raise ValueError(f"ranked must be {f'1 to {K} distinct candidates' if self._ranks else 'empty'}, "
                             f"it is {ranked.dtype} {ranked.shape}")
        prediction = Prediction(arrays["grasps"], arrays["scores"], self.detector.anchor_boxes(size, self.full_image),
                                arrays["deltas"], arrays["inside"], grid, ranked if self._ranks else None)
        return prediction, size

    def save(self, image_path, prediction: Prediction, image_size: tuple[int, int]) -> None:
        """Store a prediction of this model for an ``(H, W)`` image, atomically. A failure to
        write (disk full, read-only) is logged once per model and otherwise ignored: the
        cache only saves time."""
        temp = None
        try:
            path, meta = self._where(image_path)
            buffer = io.BytesIO()
            np.savez(buffer, meta=np.array(json.dumps(meta)),
                     grasps=prediction.grasps.astype(np.float64), scores=prediction.scores.astype(np.float64),
                     deltas=prediction.deltas.astype(np.float64), inside=prediction.inside.astype(bool),
                     ranked=np.zeros(0, np.int64) if prediction.ranked is None else prediction.ranked.astype(np.int64),
                     grid=np.array(prediction.grid, np.int64), image_size=np.array(image_size, np.int64))
            self.folder.mkdir(parents=True, exist_ok=True)
            temp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
            temp.write_bytes(buffer.getvalue())
            os.replace(temp, path)
        except OSError as error:
            if temp is not None:
                temp.unlink(missing_ok=True)
            if not self._save_failed:
                log.warning("cannot write the prediction cache in %s (%s): predictions are not cached",
                            self.folder, error)
            self._save_failed = True
