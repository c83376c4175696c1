"""k-fold cross-validation: for each fold, train on the others and score the held-out one.

    grasp-viz cv --dataset ../shared/data/cornell --split object --iterations 300 --out runs/cv-object

Model selection inside a fold uses the validation part of its training folds (``train.py``);
the test fold is scored once, at the end, with the paper's protocol. The summary gives the
Table I row and Table II column as mean and standard deviation over folds.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items
from grasp_viz.detector import Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.train import TrainConfig, split_ids, train_or_resume


def cross_validate(cfg: TrainConfig, folds: list[int] | None = None) -> dict:
    """Train and score each fold (all of them by default); writes ``cfg.out/summary.json``.

    Each fold is scored twice: with the checkpoint kept by validation (``best.pt``, the
    summary's top level) and with the last step's weights (``summary["last_step"]``), so the
    effect of model selection on a small validation part is measured, not assumed; with
    ``cfg.ema``, a third time with the averaged weights (``summary["ema"]``). A long
    cross-validation may span days: call it again with the same settings and each fold that
    finished is scored without training, a cut one resumes (``train_or_resume``); the summary is
    rewritten after every fold.

    The last step is also scored on the fold's own training images of ``cfg.dataset`` (not the
    crops or extra roots): ``summary["last_step"]["fit"]``. A model that misses as many of the
    images it trained on as of its test fold underfits; one that gets them all and misses test
    images overfits.
    """
    data = open_cornell(cfg.dataset)
    kept, last, ema, fit = [], [], [], []
    for fold in folds if folds is not None else range(cfg.folds):
        fold_cfg = replace(cfg, fold=fold, out=cfg.out / f"fold{fold}")
        checkpoint = train_or_resume(fold_cfg)
        train_ids, _, test_ids = split_ids(fold_cfg, data.ids)
        test_items = cornell_items(data, test_ids)
        scored = ((kept, checkpoint), (last, fold_cfg.out / "last.pt")) + ((ema, fold_cfg.out / "ema.pt"),) * (cfg.ema > 0)
        detectors = {path: Detector.load(path) for _, path in scored}  # best.pt may be last.pt: load it once
        for results, path in scored:
            results.append({**evaluate_items(detectors[path], test_items).to_json(), "fold": fold})
        fit.append(evaluate_items(detectors[fold_cfg.out / "last.pt"], cornell_items(data, train_ids)).accuracy)
        print(f"fold {fold}: {len(test_items)} test images, top-1 {100 * kept[-1]['accuracy']:.1f} % "
              f"(last step: {100 * last[-1]['accuracy']:.1f} %"
              + (f", EMA: {100 * ema[-1]['accuracy']:.1f} %" if ema else "")
              + f"; last step on its {len(train_ids)} training images: {100 * fit[-1]:.1f} %)", flush=True)
        summary = {"split": cfg.split, **_summarise(kept),
                   "last_step": {**_summarise(last), "fit": {"per_fold": fit, "mean": float(np.mean(fit)),
                                                           "std": float(np.std(fit))}}}
        if ema:
            summary["ema"] = _summarise(ema)
        (cfg.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")  # after each fold: readable midway
    return summary


def _summarise(results: list[dict]) -> dict:
    """The folds' results and, per metric threshold, their mean and standard deviation."""
    summary = {"folds": [r["fold"] for r in results], "per_fold": results}
    for table in ("table_i_jaccard_at_30deg", "table_ii_angle_at_25pct"):
        summary[table] = {key: {"mean": float(np.mean([r[table][key] for r in results])),
                                "std": float(np.std([r[table][key] for r in results]))}
                          for key in results[0][table]}
    return summary


def report(summary: dict) -> str:
    def row(part, table):
        return "  ".join(f"{k}: {100 * v['mean']:.1f} ± {100 * v['std']:.1f}" for k, v in part[table].items())

    lines = [f"{summary['split']}-wise, folds {summary['folds']}"]
    parts = [("kept by validation", summary), ("last step", summary["last_step"])]
    for title, part in parts + ([("weight average (EMA)", summary["ema"])] if "ema" in summary else []):
        lines += [f"{title}:",
                  f"  Table I  (angle < 30 deg), Jaccard >  {row(part, 'table_i_jaccard_at_30deg')}",
                  f"  Table II (Jaccard > 25 %), angle <    {row(part, 'table_ii_angle_at_25pct')}"]
    fit = summary["last_step"]["fit"]
    lines.append(f"last step on its own training images: top-1 {100 * fit['mean']:.1f} ± {100 * fit['std']:.1f} "
                 f"(per fold {', '.join(f'{100 * f:.1f}' for f in fit['per_fold'])})")
    return "\n".join(lines)
