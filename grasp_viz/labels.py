"""Label corrections: grasps added, predictions accepted, original labels marked wrong.

The dataset is never modified. Corrections live in a labels directory, one JSON file per image
(``<id>.json``), each change written atomically (temporary file, fsync, rename) under an OS
file lock before the call returns -- so a crash at any moment leaves the last confirmed state
readable, and two processes on one directory never lose each other's edits.

Every label has a stable uid, and every change says which entries it changes from what to
what (``Change``): a change whose entries are no longer as the caller saw them (another tab or
process edited that label) is refused with ``Conflict``; edits of other labels never conflict.
Undo and redo are such changes too. Every grasp that enters -- from the app or from a file on
disk -- passes ``check_grasp``.

File format::

    {"id": "pcd0100", "revision": 3, "next": 4,          # next: the last uid number given
     "added":    [{"uid": "a1", "grasp": [x, y, w, h, theta], "source": "added" | "accepted",
                   "model": "...", "score": 0.93, "time": "2026-12-14T18:00:00+00:00"}],
     "removed":  [{"uid": "o2", "index": 2, "grasp": [...], "time": "..."}],   # cpos row 2
     "rejected": [{"uid": "r3", "grasp": [...], "time": "..."}]}   # review-queue rejections
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import math
import os
import tempfile
import threading
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from grasp_viz.cornell import (IMAGE_SUFFIX, MIN_SIDE, CornellDataset, CornellFormatError, atomic_write_text, within_margin,
                               write_rectangles)
from grasp_viz.geometry import grasps_to_corners


def default_labels_dir(dataset_root) -> Path:
    """``$XDG_DATA_HOME/grasp-viz/labels/<folder>-<hash>`` (``~/.local/share`` by default):
    outside the dataset, and one folder per dataset path."""
    root = Path(dataset_root).resolve()
    base = Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share"))
    return base / "grasp-viz" / "labels" / f"{root.name}-{hashlib.sha1(str(root).encode()).hexdigest()[:8]}"


class Conflict(RuntimeError):
    """The label changed since the caller last saw it (another tab or process)."""


LOCK_NAME = ".lock"  # the cross-process lock file of a labels directory
LISTS = {"a": "added", "o": "removed", "r": "rejected"}  # uid prefix -> the list its entries live in


@dataclass(frozen=True, eq=False)
class Label:
    """One grasp of the corrected set, with where it came from.

    ``uid`` is stable for the label's life: ``o<row>`` for an original (its cpos row),
    ``a<n>`` for an addition (never reused). Selections and undo steps hold it, never a
    position in a list, so another tab's edit cannot make them point at another label."""

    grasp: np.ndarray  # (5,)
    source: str  # "original" | "added" | "accepted"
    uid: str
    entry: dict | None = None  # the addition's stored entry as read; None for an original
    model: str | None = None
    score: float | None = None
    time: str | None = None


@dataclass(frozen=True)
class Change:
    """One saved edit of one image as ``(uid, before, after)`` entry states (``None``:
    absent). Undo applies it backwards and redo forwards, each only where the entries are
    still as this change left them, so an undo never takes back another tab's edit."""

    id: str
    slots: tuple[tuple[str, dict | None, dict | None], ...]
    revision: int  # the image's revision once this change was on disk


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def check_grasp(grasp, image_size) -> list[float]:
    """The one check of every grasp entering the store (drawn, dragged, accepted, confirmed,
    read from disk): five finite numbers, w and h of at least ``MIN_SIDE``, the centre inside
    the ``(W, H)`` image and every corner within the ``OUTSIDE_MARGIN`` band that the Cornell
    reader accepts -- so that an exported set always reads back. Returns it as floats."""
    values = np.asarray(grasp, dtype=float).reshape(-1)
    if values.shape != (5,) or not np.isfinite(values).all():
        raise ValueError(f"a grasp is 5 finite numbers (x, y, w, h, theta), got {list(values)}")
    x, y, w, h, _ = values
    width, height = image_size
    if min(w, h) < MIN_SIDE:
        raise ValueError(f"grasp sizes must be positive, got w={w:g}, h={h:g}")
    if not (0 <= x <= width and 0 <= y <= height):
        raise ValueError(f"grasp centre ({x:.1f}, {y:.1f}) is outside the {width}x{height} image")
    if not within_margin(grasps_to_corners(values[None])[0], image_size).all():
        raise ValueError(f"grasp {[round(v, 1) for v in values]} reaches far outside the {width}x{height} image")
    return [float(v) for v in values]


def _checked(data, id: str, sample) -> dict:
    """A store file's content, checked entry by entry and normalised: files written before
    labels had uids get them here, in order, so every read of one file gives the same."""
    if not isinstance(data, dict):
        raise ValueError(f"expected a JSON object, got {type(data).__name__}")
    if data.get("id") != id:
        raise ValueError(f"its id is {data.get('id')!r}, not {id!r}")
    out = {"id": id, "revision": data.get("revision"), "next": data.get("next", 0),
           "added": [], "removed": [], "rejected": []}
    for key in ("revision", "next"):
        if type(out[key]) is not int or out[key] < 0:  # type(): True is an int to isinstance
            raise ValueError(f"{key!r} must be a whole number, got {out[key]!r}")
    for key in LISTS.values():
        if not isinstance(data.get(key, []), list):
            raise ValueError(f"{key!r} must be a list")

    def uid(entry, prefix):
        if "uid" not in entry:
            out["next"] += 1
            return f"{prefix}{out['next']}"
        if not isinstance(entry["uid"], str) or not entry["uid"].startswith(prefix) or len(entry["uid"]) < 2:
            raise ValueError(f"bad uid {entry['uid']!r}")
        return entry["uid"]

    for i, entry in enumerate(data.get("added", [])):
        try:
            if not isinstance(entry, dict) or entry.get("source") not in ("added", "accepted"):
                raise ValueError("expected an object with source 'added' or 'accepted'")
            score = entry.get("score")
            if score is not None and (type(score) not in (int, float) or not math.isfinite(score)):
                raise ValueError(f"score must be a finite number, got {score!r}")
            grasp = check_grasp(entry["grasp"], sample.image_size)
            out["added"].append({**entry, "uid": uid(entry, "a"), "grasp": grasp})
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"added[{i}]: {error}") from None
    for i, entry in enumerate(data.get("removed", [])):
        if not isinstance(entry, dict) or type(entry.get("index")) is not int or not 0 <= entry["index"] < len(sample.pos):
            raise ValueError(f"removed[{i}]: 'index' must be a row of the {len(sample.pos)} cpos rectangles")
        out["removed"].append({**entry, "uid": f"o{entry['index']}"})
    for i, entry in enumerate(data.get("rejected", [])):
        entry = entry if isinstance(entry, dict) else {"grasp": entry}  # earlier files: bare grasps
        try:
            out["rejected"].append({**entry, "uid": uid(entry, "r"), "grasp": check_grasp(entry["grasp"], sample.image_size)})
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"rejected[{i}]: {error}") from None
    uids = [e["uid"] for key in LISTS.values() for e in out[key]]
    if len(set(uids)) != len(uids):
        raise ValueError("a uid (or a removed row) appears twice")
    return out


def _entry_of(data: dict, uid: str) -> dict | None:
    for entry in data[LISTS[uid[0]]]:
        if entry["uid"] == uid:
            return entry
    return None


def _put(data: dict, uid: str, entry: dict | None) -> None:
    """Set the state of ``uid`` (``None`` removes its entry)."""
    entries = data[LISTS[uid[0]]]
    kept = [e for e in entries if e["uid"] != uid]
    if entry is not None:
        at = next((i for i, e in enumerate(entries) if e["uid"] == uid), len(entries))
        kept.insert(at, entry)
    entries[:] = kept


class LabelStore:
    """The corrections of one dataset, in one directory; every read-modify-write holds an OS
    file lock on ``<directory>/.lock``, so several processes (two ``serve`` runs on one
    dataset) and threads never lose each other's edits."""

    def __init__(self, directory, dataset: CornellDataset):
        self.directory = Path(directory)
        if self.directory.resolve() == Path(dataset.root).resolve():
            raise ValueError(f"the labels directory must not be the dataset itself: {self.directory}")
        self.dataset = dataset
        self._lock = threading.Lock()
        if self.directory.is_dir():
            try:
                self._remove_orphans()
            except OSError:  # read-only: reads still work, edits will say why they fail
                pass

    @classmethod
    def existing(cls, directory, dataset: CornellDataset) -> "LabelStore":
        """The store of a directory that must exist already: for its readers (``train``,
        ``eval --labels``), where a missing one is a mistyped path, which would otherwise be read
        as no corrections at all and train or score on the dataset's own labels."""
        if not Path(directory).is_dir():
            raise ValueError(f"--labels {directory}: no such directory (the labels directory serve writes)")
        return cls(directory, dataset)

    def _path(self, id: str) -> Path:
        return self.directory / f"{id}.json"

    @contextmanager
    def _locked(self):
        """This process's threads, then every process: an exclusive ``flock``."""
        with self._lock:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.directory / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # releases the lock

    def _remove_orphans(self) -> None:
        """Temporary files of saves killed before their rename. Writers hold the lock while
        a temporary file exists, so one seen under the lock is an orphan."""
        with self._locked():
            for temp in self.directory.glob(".*.json.*.tmp"):
                temp.unlink(missing_ok=True)

    def read(self, id: str) -> dict:
        """The corrections of one image (empty if none), checked entry by entry. A file that
        is not what this store writes raises a ``CornellFormatError`` naming it; the original
        labels are untouched either way."""
        sample = self.dataset[id]  # unknown ids fail here, clearly
        path = self._path(id)
        if not os.path.lexists(path):
            return {"id": id, "revision": 0, "next": 0, "added": [], "removed": [], "rejected": []}
        try:
            if not path.is_file():
                raise ValueError("not a regular file")
            data = json.loads(path.read_text(encoding="utf-8"))
            return _checked(data, id, sample)
        except (OSError, UnicodeDecodeError, RecursionError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise CornellFormatError(path, None, f"corrupt corrections file ({error}); the original labels "
                                     "still load, move this file away to start over") from None

    def labels(self, id: str) -> list[Label]:
        """The corrected positives of one image: originals not marked wrong, then additions."""
        data = self.read(id)
        removed = {entry["index"] for entry in data["removed"]}
        out = [Label(g, "original", f"o{i}") for i, g in enumerate(self.dataset[id].pos) if i not in removed]
        out += [Label(np.array(e["grasp"], float), e["source"], e["uid"], e, e.get("model"), e.get("score"), e.get("time"))
                for e in data["added"]]
        return out

    def corrected(self, id: str) -> np.ndarray:
        """``(N, 5)`` positives after the corrections."""
        return np.array([label.grasp for label in self.labels(id)], float).reshape(-1, 5)

    def rejected(self, id: str) -> np.ndarray:
        """``(R, 5)`` predictions rejected in the review queue."""
        return np.array([e["grasp"] for e in self.read(id)["rejected"]], float).reshape(-1, 5)

    def _edit(self, id: str, build) -> Change:
        """Under the lock: ``build(data)`` gives ``[(uid, expected, new)]``; every entry must
        still be as expected (else ``Conflict``, nothing written), then all are set at once
        and written atomically as the next revision."""
        with self._locked():
            data = self.read(id)
            slots = build(data)
            for uid, expected, _ in slots:
                if _entry_of(data, uid) != expected:
                    raise Conflict(f"{id}: label {uid} was changed in another tab or process since you saw it")
            for uid, _, new in slots:
                _put(data, uid, new)
            data["revision"] += 1
            atomic_write_text(self._path(id), json.dumps(data, indent=1, allow_nan=False) + "\n")
            return Change(id, tuple(slots), data["revision"])

    def _new_uid(self, data: dict, prefix: str) -> str:
        data["next"] += 1
        return f"{prefix}{data['next']}"

    def add(self, id: str, grasp, source: str = "added", model: str | None = None,
            score: float | None = None) -> Change:
        """Add a grasp (``source="accepted"`` for a prediction, with its model and score)."""
        return self.add_many(id, [grasp], [score], model, source)

    def add_many(self, id: str, grasps, scores, model: str | None, source: str = "accepted") -> Change:
        """Add several grasps in one change (one revision, one undo step)."""
        size = self.dataset[id].image_size
        checked = [check_grasp(g, size) for g in np.asarray(grasps, float).reshape(-1, 5)]

        def build(data):
            slots = []
            for grasp, score in zip(checked, scores):
                entry = {"uid": self._new_uid(data, "a"), "grasp": grasp, "source": source, "time": _now()}
                if source == "accepted":
                    entry.update(model=model, score=None if score is None else float(score))
                slots.append((entry["uid"], None, entry))
            return slots
        return self._edit(id, build)

    def reject(self, id: str, grasp) -> Change:
        """Remember a prediction the user said is no grasp, so the review queue skips it."""
        grasp = check_grasp(grasp, self.dataset[id].image_size)

        def build(data):
            uid = self._new_uid(data, "r")
            return [(uid, None, {"uid": uid, "grasp": grasp, "time": _now()})]
        return self._edit(id, build)

    def remove(self, id: str, label: Label) -> Change:
        """Take a label, as the caller saw it, out of the corrected set: an original is marked
        wrong (its file stays as it is), an addition is deleted."""
        if label.source == "original":
            row = int(label.uid[1:])
            return self._edit(id, lambda data: [(label.uid, None, {"uid": label.uid, "index": row,
                                                                    "grasp": label.grasp.tolist(), "time": _now()})])
        return self._edit(id, lambda data: [(label.uid, label.entry, None)])

    def replace(self, id: str, label: Label, grasp) -> Change:
        """Move / turn / resize a label as the caller saw it: an addition is edited in place; an
        original is marked wrong and its edited copy added (provenance "added", row noted)."""
        grasp = check_grasp(grasp, self.dataset[id].image_size)
        if label.source != "original":
            return self._edit(id, lambda data: [(label.uid, label.entry, {**label.entry, "grasp": grasp, "time": _now()})])
        row = int(label.uid[1:])

        def build(data):
            copy = self._new_uid(data, "a")
            return [(label.uid, None, {"uid": label.uid, "index": row, "grasp": label.grasp.tolist(), "time": _now()}),
                    (copy, None, {"uid": copy, "grasp": grasp, "source": "added", "edited_from": row, "time": _now()})]
        return self._edit(id, build)

    def undo(self, change: Change) -> Change:
        """Take ``change`` back where its entries are still as it left them (else ``Conflict``);
        returns the undoing change, which ``undo`` takes back in turn (that is redo)."""
        return self._edit(change.id, lambda data: [(uid, after, before) for uid, before, after in change.slots])

    def export_cornell(self, out_dir) -> Path:
        """The corrected set as a flat Cornell root (images linked or copied, cpos corrected,
        cneg as in the dataset) that ``grasp-viz train`` and ``eval`` read like any other."""
        out = Path(out_dir)
        if out.resolve() == Path(self.dataset.root).resolve():
            raise ValueError("export into a new folder, not over the dataset")
        out.mkdir(parents=True, exist_ok=True)
        for sample in self.dataset:
            image = out / f"{sample.id}{IMAGE_SUFFIX}"  # Cornell's name, whatever the dataset's layout
            if not image.exists():
                try:
                    os.link(sample.image_path, image)
                except OSError:
                    image.write_bytes(sample.image_path.read_bytes())
            write_rectangles(out / f"{sample.id}cpos.txt", self.corrected(sample.id))
            write_rectangles(out / f"{sample.id}cneg.txt", sample.neg)
        return out

    def export_zip(self) -> bytes:
        """The corrected ``cpos`` / ``cneg`` files (no images) as a zip, for a browser download;
        unzipped beside the dataset's images it is a Cornell root."""
        buffer = io.BytesIO()
        with tempfile.TemporaryDirectory() as tmp, zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for sample in self.dataset:
                for suffix, grasps in (("cpos", self.corrected(sample.id)), ("cneg", sample.neg)):
                    path = Path(tmp) / f"{sample.id}{suffix}.txt"
                    write_rectangles(path, grasps)
                    archive.write(path, path.name)
        return buffer.getvalue()

    def export_json(self) -> dict:
        """Every image's corrected labels with their provenance."""
        return {"dataset": str(self.dataset.root), "images": [
            {"id": id, "labels": [{"uid": l.uid, "grasp": l.grasp.tolist(), "source": l.source, "model": l.model,
                                   "score": l.score, "time": l.time} for l in self.labels(id)]}
            for id in self.dataset.ids]}
