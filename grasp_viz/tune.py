"""Hyper-parameter attempts, scored on validation parts of the training folds only.

    grasp-viz tune --dataset ../shared/data/cornell --crops ../shared/data/cornell-crops --iterations 300

Each attempt changes a few fields of the base ``TrainConfig``. For every attempt and every
fold in ``folds``, the model trains on that fold's training side minus a validation part of
a quarter (20 of the 80 images of folder 01) and is scored on that part with the weights of
its *last* step: no checkpoint is picked by the score it is compared with, and no test
fold's image is scored. The base recipe is run in the same call, so every attempt has a
baseline measured on the same machine, splits and budget.

Two rows are yardsticks rather than recipes: ``baseline, seed 1`` retrains the base recipe
with another training seed (initialisation, augmentation, batch order) on the same split,
which shows how far a rerun alone moves the score; ``test-time full image`` trains nothing
and scores the baseline's models on the whole 640x480 image instead of the centre 320 crop.
"""

from __future__ import annotations

import json
import re
from dataclasses import fields, replace

import numpy as np

from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items
from grasp_viz.detector import Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.train import TrainConfig, split_ids, train_or_resume

# What the paper and its code suggest trying: the co-author's configs use 48 px anchors, and
# their later ones k = 4 (docs/fcgn-reference.md, Sec. 2); the rest vary the recipe of Sec. V-A.
ATTEMPTS = {
    "baseline": lambda c: c,
    "baseline, seed 1": lambda c: replace(c, train_seed=1),
    "anchor 48 px": lambda c: replace(c, anchor_size=48.0),
    "lr 1e-3": lambda c: replace(c, lr=1e-3),
    "2x iterations": lambda c: replace(c, iterations=2 * c.iterations, eval_every=2 * c.iterations),
    "k = 4 anchors": lambda c: replace(c, k=4),
    "stronger augmentation (±80 px, ±30°)": lambda c: replace(c, max_shift=80.0, max_angle=30.0),
    "weaker augmentation (±25 px, ±5°)": lambda c: replace(c, max_shift=25.0, max_angle=5.0),
}
FOLDS = (0, 1)  # outer folds whose training sides give the validation parts
VAL_FRACTION = 0.25


def tune(base: TrainConfig, only: list[str] | None = None, folds=FOLDS) -> dict:
    """Run the attempts (all by default, the baseline always); writes ``base.out/summary.json``.

    Returns ``{"attempts": {name: {"changes", "per_fold": [{"fold", "val_ids", "top1"}], "mean"}}}``,
    top-1 as fractions. A fold already run (its ``result.json`` exists) is read, not retrained,
    and a cut training resumes from its last checkpoint (``train_or_resume``), so an
    interrupted call carries on where it stopped; give a new ``out`` for a new base recipe.
    """
    unknown = set(only or ()) - set(ATTEMPTS)
    if unknown:
        raise ValueError(f"unknown attempts {sorted(unknown)}; known: {list(ATTEMPTS)}")
    names = ["baseline"] + [n for n in ATTEMPTS if n != "baseline" and (only is None or n in only)]
    data = open_cornell(base.dataset)
    base = replace(base, val_fraction=VAL_FRACTION, eval_every=base.iterations)
    summary = {"base": {"iterations": base.iterations, "crops": base.crops is not None, "split": base.split},
               "attempts": {}}
    for name in names:
        per_fold, changes = [], None
        for fold in folds:
            cfg = ATTEMPTS[name](replace(base, fold=fold, out=base.out / _slug(name) / f"fold{fold}"))
            changes = {f.name: getattr(cfg, f.name) for f in fields(cfg)
                       if f.name not in ("fold", "out") and getattr(cfg, f.name) != getattr(base, f.name)}
            per_fold.append(_run(cfg, data, name == "baseline"))
        summary["attempts"][name] = {"changes": changes, "per_fold": per_fold,
                                     "mean": float(np.mean([r["top1"] for r in per_fold]))}
        if name == "baseline":
            summary["attempts"]["test-time full image"] = {
                "changes": {"full_image": True}, "per_fold": [dict(r, top1=r["top1_full_image"]) for r in per_fold],
                "mean": float(np.mean([r["top1_full_image"] for r in per_fold]))}
        print(f"{name}: val top-1 {_percent(summary['attempts'][name])}", flush=True)
        (base.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")  # after each: readable midway
    return summary


def _run(cfg: TrainConfig, data, full_image: bool) -> dict:
    """Train one attempt on one fold and score its validation part (or read the saved result)."""
    saved = cfg.out / "result.json"
    if saved.exists():
        return json.loads(saved.read_text())
    train_or_resume(cfg)  # a cut run resumes
    _, val_ids, test_ids = split_ids(cfg, data.ids)
    assert not set(val_ids) & set(test_ids), "a validation part must not touch the test fold"
    detector = Detector.load(cfg.out / "last.pt")
    items = cornell_items(data, val_ids)
    result = {"fold": cfg.fold, "val_ids": val_ids, "top1": evaluate_items(detector, items).accuracy}
    if full_image:
        result["top1_full_image"] = evaluate_items(detector, items, full_image=True).accuracy
    saved.write_text(json.dumps(result) + "\n")
    return result


def report(summary: dict) -> str:
    """One line per attempt: mean val top-1, per fold, and the difference to the baseline."""
    baseline = summary["attempts"]["baseline"]["mean"]
    lines = [f"validation parts of folds {[r['fold'] for r in summary['attempts']['baseline']['per_fold']]}, "
             f"{summary['base']['iterations']} iterations, crops: {summary['base']['crops']}"]
    for name, attempt in summary["attempts"].items():
        delta = "" if name == "baseline" else f"  ({100 * (attempt['mean'] - baseline):+.1f} points)"
        lines.append(f"{name:40s} {_percent(attempt)}{delta}")
    return "\n".join(lines)


def _percent(attempt: dict) -> str:
    folds = ", ".join(f"{100 * r['top1']:.0f}" for r in attempt["per_fold"])
    return f"{100 * attempt['mean']:.1f} % (folds: {folds})"


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
