"""Fine-tune the current detector on the corrected labels, in a separate process.

The tool stays responsive because training runs as ``grasp-viz train`` in a child process;
this object only starts it, reads its per-iteration log, stops it, and scores the result.
New checkpoints go to ``<labels dir>/models/v<N>/`` -- never over the shipped model.

The retrain holds out one fold of the corrected set (object-wise when the dataset has an
object map, else image-wise: 1/``HELD_OUT_FOLDS`` of the images) and never trains on it;
before / after is scored there, so it says whether the corrections helped on images neither
the corrections' fine-tuning nor its model selection saw.
"""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from grasp_viz.data import Item, trained_count
from grasp_viz.detector import Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.labels import LabelStore
from grasp_viz.splits import find_object_map

ITERATIONS = 150  # the default retrain: about 2 minutes of CPU at 13 images / s
LR = 1e-4  # a third of training's: fine-tuning from a trained model
HELD_OUT_FOLDS = 5  # fold 0 of 5 is held out: 20 of Cornell folder 01's 100 images
ERROR_LINES = 20  # the child's last stderr lines kept in memory (a full disk cannot lose them)


@dataclass
class Status:
    state: str = "idle"  # "idle" | "running" | "done" | "failed" | "stopped"
    step: int = 0
    total: int = ITERATIONS
    losses: list[float] = field(default_factory=list)
    message: str = ""
    checkpoint: Path | None = None


class Retrainer:
    def __init__(self, dataset_root, store: LabelStore, iterations: int = ITERATIONS, batch_size: int = 8):
        self.dataset_root, self.store = Path(dataset_root), store
        self.iterations, self.batch_size = iterations, batch_size
        self.process: subprocess.Popen | None = None
        self.out: Path | None = None
        self.errors: collections.deque = collections.deque(maxlen=ERROR_LINES)
        self.status = Status(total=iterations)

    @property
    def models_dir(self) -> Path:
        return self.store.directory / "models"

    def start(self, init: Path) -> None:
        if self.process is not None and self.process.poll() is None:
            raise RuntimeError("a retrain is already running")
        number = 1 + max([int(p.name[1:]) for p in self.models_dir.glob("v*") if p.name[1:].isdigit()], default=0)
        self.out = self.models_dir / f"v{number}"
        self.out.mkdir(parents=True)
        try:
            find_object_map(self.dataset_root)
            split = "object"
        except FileNotFoundError:
            split = "image"
        command = [sys.executable, "-m", "grasp_viz.cli", "train", "--dataset", str(self.dataset_root),
                   "--labels", str(self.store.directory), "--init", str(init), "--iterations", str(self.iterations),
                   "--batch-size", str(self.batch_size), "--lr", str(LR), "--schedule", "cosine",
                   "--split", split, "--fold", "0", "--folds", str(HELD_OUT_FOLDS), "--val-fraction", "0",
                   "--eval-every", str(self.iterations), "--out", str(self.out), "--log", str(self.out / "log.jsonl"),
                   "--no-pretrained", "--no-progress"]
        self.errors = collections.deque(maxlen=ERROR_LINES)
        self.process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                        errors="replace")
        self.reader = threading.Thread(target=self._read_errors, args=(self.process, self.errors), daemon=True)
        self.reader.start()
        self.status = Status("running", total=self.iterations)

    def _read_errors(self, process: subprocess.Popen, errors: collections.deque) -> None:
        """Keep the child's last stderr lines in memory, and copy them to ``stderr.txt`` while
        the disk takes them."""
        try:
            copy = open(self.out / "stderr.txt", "w")
        except OSError:
            copy = None
        for line in process.stderr:
            errors.append(line.rstrip())
            try:
                if copy is not None:
                    copy.write(line)
                    copy.flush()
            except OSError:
                copy = None
        if copy is not None:
            try:
                copy.close()
            except OSError:
                pass

    def poll(self) -> Status:
        """Read the child's progress; notice when it ends, well or not."""
        if self.process is None or self.status.state != "running":
            return self.status
        log = self.out / "log.jsonl"
        try:
            records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            self.status.step = len(records)
            self.status.losses = [r["loss"] for r in records]
        except (OSError, ValueError):  # not there yet, or a torn last line: the next poll reads it
            pass
        code = self.process.poll()
        if code is not None:
            self.reader.join(5)
            last = self.out / "last.pt"
            if code == 0 and last.exists():
                self.status.state, self.status.checkpoint = "done", last
            else:
                self.status.state, self.status.message = "failed", failure(code, list(self.errors))
        return self.status

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(10)
            self.status.state, self.status.message = "stopped", "stopped by the user; the model is unchanged"


def failure(code: int, errors: list[str]) -> str:
    """Why a training child ended badly, as a user reads it: the signal or exit code, and its
    last error lines (its ``grasp-viz train: error: ...`` line when it gave one)."""
    if code < 0:
        name = signal.Signals(-code).name
        why = f"killed by {name}" + (" (e.g. out of memory, or kill -9)" if name == "SIGKILL" else "")
    else:
        why = f"exit code {code}"
    said = [line for line in errors if line.strip()]
    errors_said = [line for line in said if "error" in line.lower()] or said
    return f"training {why}" + (": " + " / ".join(errors_said[-3:]) if errors_said else " (it printed nothing)") \
        + "; the model is unchanged"


@dataclass(frozen=True)
class Comparison:
    """Top-1 of the model before and after a retrain on the images it held out."""

    ids: list[str]
    split: str  # how they were held out: "object" or "image"
    correct: dict[str, np.ndarray]  # "before / original" ... "after / corrected" -> (n,) bool per image
    seen_before: int  # of them, images the model before was trained on

    def fixed(self) -> list[str]:
        """Wrong before, right after, against the corrected labels."""
        return self._turned(True)

    def broken(self) -> list[str]:
        """Right before, wrong after, against the corrected labels."""
        return self._turned(False)

    def _turned(self, to: bool) -> list[str]:
        before, after = self.correct["before / corrected"], self.correct["after / corrected"]
        return [i for i, b, a in zip(self.ids, before, after) if a == to and b != to]

    def text(self) -> str:
        n = len(self.ids)
        if n == 0:
            return "No held-out images: before / after cannot be scored."
        rate = {key: f"{100 * v.mean():.0f} % ({int(v.sum())}/{n})" for key, v in self.correct.items()}
        lines = [f"**Before → after** on {n} held-out images ({self.split}-wise, never trained on by the retrain):",
                 f"- corrected labels: {rate['before / corrected']} → {rate['after / corrected']}",
                 f"- original labels: {rate['before / original']} → {rate['after / original']}",
                 f"- fixed {len(self.fixed())}: {', '.join(self.fixed()) or '-'}; broken {len(self.broken())}: "
                 f"{', '.join(self.broken()) or '-'}"]
        if self.seen_before:
            lines.append(f"- the model before had trained on {self.seen_before} of them: its 'before' is optimistic")
        return "\n".join(lines)


def before_after(old: Detector, new: Detector, store: LabelStore, ids: list[str], split: str = "image") -> Comparison:
    """Score both models on ``ids`` against the original and the corrected labels."""
    data = store.dataset
    images = {i: data.load_image(i) for i in ids}
    labels = {"original": [data[i].pos for i in ids], "corrected": [store.corrected(i) for i in ids]}
    correct = {f"{name} / {kind}": evaluate_items(model, [Item(i, images[i], g) for i, g in zip(ids, grasps)]).correct()
               for name, model in (("before", old), ("after", new)) for kind, grasps in labels.items()}
    seen = trained_count(old.meta.get("trained_on", []), images.values())  # as `eval` recognises them
    return Comparison(list(ids), split, correct, seen)
