"""A second stage that re-ranks each image's best candidates (not the paper's; issue 12).

Why: the paper's score P(graspable) is trained on anchor matching (Sec. III-C: the GT centre in
the anchor's cell, its angle in the anchor's bin), while the benchmark takes the top-1 under
another rule (Jaccard > 25 %, angle < 30 deg). In the cross-validation the right grasp is
among the 3 best candidates for 96-98 % of held-out images and at the top for 78-83 %. A
logistic regression over a few features of the ``K`` best candidates, fitted on the training
images' own candidates with the benchmark's rule as the label, picks among them. The models
rank their own training images about as well as held-out ones (model card), so those
candidates show the same kind of errors.

    reranker = fit([features(p, size) for p, size in train], [is_correct(...) for ...])
    order = rerank(prediction, image_size, reranker)  # the K re-ranked first, then the rest

``measure`` (``grasp-viz cv-rerank RUN``) scores it on a cross-validation's folds; ``Detector``
does not apply it (the model card says why).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from grasp_viz.compare import sign_test
from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items
from grasp_viz.detector import Detector, Prediction, agree
from grasp_viz.metric import is_correct

K = 10  # candidates re-ranked per image: the right grasp is among the 10 best for ~100 %
POOL = 20  # the cluster feature counts agreement among this many best candidates
L2 = 1e-2  # weight of the ridge penalty on the mean log-loss (standardised features)
FEATURES = ("logit", "rank", "cluster", "log_w", "log_h", "log_aspect", "abs_t_theta", "abs_tx", "abs_ty",
            "centre_distance", "gap")


def candidates(prediction: Prediction) -> np.ndarray:
    """``(P,)`` indices of the ``POOL`` best candidates inside the network input, best first (of
    all candidates where none is inside, as ``Prediction.top1`` falls back)."""
    order = prediction.order()
    inside = order[prediction.inside[order]]
    return inside[:POOL] if len(inside) else order[:POOL]


def features(prediction: Prediction, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The ``K`` best candidates of one image and their features (``FEATURES``).

    cluster: the sum of the scores of the ``POOL`` best candidates that agree with this one
    (``detector.agree``, the TTA rule: Jaccard > 0.5 and angle < 15 deg; itself included); the offsets are eq. (2)'s raw
    ``t``; centre_distance: from the image centre (the centre crop's), in units of 160 px; gap:
    the best score minus this one's.

    Returns:
        ``(K',)`` candidate indices, best first, and ``(K', F)`` float64 (K' <= K).
    """
    pool = candidates(prediction)
    top = pool[:K]
    grasps, scores, deltas = prediction.grasps[top], prediction.scores[top], prediction.deltas[top]
    cluster = agree(grasps, prediction.grasps[pool]) @ prediction.scores[pool]  # (K',)
    h, w = image_size
    centre = grasps[:, :2] - np.array([(w - 1) / 2, (h - 1) / 2])
    p = np.clip(scores, 1e-6, 1 - 1e-6)
    columns = [np.log(p / (1 - p)), np.arange(len(top)), cluster, np.log(grasps[:, 2]), np.log(grasps[:, 3]),
               np.log(grasps[:, 2] / grasps[:, 3]), np.abs(deltas[:, 4]), np.abs(deltas[:, 0]), np.abs(deltas[:, 1]),
               np.linalg.norm(centre, axis=1) / 160, scores[0] - scores]
    return top, np.stack(columns, axis=1).astype(np.float64)


@dataclass(frozen=True)
class Reranker:
    """A fitted logistic regression on standardised features: ``(F,)`` mean, std, weights."""

    mean: np.ndarray
    std: np.ndarray
    weights: np.ndarray
    bias: float

    def logits(self, x: np.ndarray) -> np.ndarray:
        """``(N, F)`` features -> ``(N,)`` logit of "passes the benchmark's rule"."""
        return (x - self.mean) / self.std @ self.weights + self.bias

    def to_json(self) -> dict:
        return {"features": list(FEATURES), **{k: np.asarray(v).tolist() for k, v in asdict(self).items()}}


def fit(per_image: list[np.ndarray], labels: list[np.ndarray]) -> Reranker:
    """Fit on every candidate of the training images: ``per_image[i]`` ``(K_i, F)`` features,
    ``labels[i]`` ``(K_i,)`` bool (passes the metric against that image's GTs). Deterministic
    (LBFGS from zero, float64)."""
    x, y = np.concatenate(per_image), np.concatenate(labels).astype(np.float64)
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(x) != len(y) or not len(x):
        raise ValueError(f"expected candidates with {len(FEATURES)} features and one label each")
    mean, std = x.mean(0), x.std(0) + 1e-9
    xs, ys = torch.from_numpy((x - mean) / std), torch.from_numpy(y)
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xs @ w + b, ys) + L2 * (w ** 2).sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    return Reranker(mean, std, w.detach().numpy(), float(b.detach()))


def rerank(prediction: Prediction, image_size: tuple[int, int], reranker: Reranker) -> np.ndarray:
    """``(A,)`` anchor indices: the ``K`` best candidates by the re-ranker's logit (ties: the
    plain order), then every other one in ``Prediction.order``."""
    top, x = features(prediction, image_size)
    picked = top[np.argsort(-reranker.logits(x), kind="stable")]
    rest = prediction.order()
    return np.concatenate([picked, rest[~np.isin(rest, picked)]])


def measure(run, dataset) -> dict:
    """The re-ranker on a cross-validation ``run`` (``RUN/fold<F>/last.pt``, ``grasp-viz cv``):
    per fold, fitted on the candidates of the fold's own training images (the checkpoint's
    ``ids``) and scored on its validation and test images, against the plain top-1.

    Returns:
        ``{"folds": [{"fold", "weights", "test": part, "validation": part}], "test": total,
        "validation": total}``; a part lists ``images``, ``plain`` and ``reranked`` (correct
        counts), ``fixed`` and ``broken`` (ids); a total is ``total``'s.
    """
    run = Path(run)
    paths = {int(p.parent.name[4:]): p for p in run.glob("fold*/last.pt") if p.parent.name[4:].isdigit()}
    if not paths:
        raise ValueError(f"{run} holds no fold<F>/last.pt: give a grasp-viz cv output folder")
    data = open_cornell(dataset)
    folds = []
    for fold, path in sorted(paths.items()):
        detector = Detector.load(path)
        ids = detector.meta.get("ids")
        if not ids or not ids.get("train"):
            raise ValueError(f"{path} lists no training images (ids): the re-ranker has nothing to fit on")
        predicted = {part: [(item, detector.predict(item.image)) for item in cornell_items(data, ids[part])]
                     for part in ("train", "val", "test")}
        train = [(*features(prediction, item.image.shape[:2]), prediction, item) for item, prediction in predicted["train"]]
        # the label: the candidate passes the benchmark's rule against its image's GTs
        reranker = fit([x for _, x, _, _ in train], [is_correct(p.grasps[top], item.grasps) for top, _, p, item in train])
        entry = {"fold": fold, "weights": reranker.to_json()}
        for part, name in (("val", "validation"), ("test", "test")):
            plain, reranked = {}, {}
            for item, prediction in predicted[part]:
                plain[item.id] = bool(is_correct(prediction.top1()[None], item.grasps)[0])
                pick = rerank(prediction, item.image.shape[:2], reranker)[0]
                reranked[item.id] = bool(is_correct(prediction.grasps[pick][None], item.grasps)[0])
            entry[name] = {"images": len(plain), "plain": sum(plain.values()), "reranked": sum(reranked.values()),
                           "fixed": [i for i in plain if reranked[i] and not plain[i]],
                           "broken": [i for i in plain if plain[i] and not reranked[i]]}
        folds.append(entry)
    return {"run": str(run), "folds": folds, **{name: total([f[name] for f in folds]) for name in ("test", "validation")}}


def total(parts: list[dict]) -> dict:
    """Folds' parts (``measure``'s) together: the counts, the sign test ``p`` of all images fixed
    against all broken, and, per fold as cv's summary gives it, the mean and std of the plain and
    the re-ranked top-1 and of their change."""
    fixed, broken = sum(len(p["fixed"]) for p in parts), sum(len(p["broken"]) for p in parts)
    plain, reranked = (np.array([p[key] / p["images"] for p in parts]) for key in ("plain", "reranked"))
    return {"images": sum(p["images"] for p in parts), "plain": sum(p["plain"] for p in parts),
            "reranked": sum(p["reranked"] for p in parts), "fixed": fixed, "broken": broken,
            "p": sign_test(fixed, broken),
            **{key: {"mean": float(v.mean()), "std": float(v.std())}
               for key, v in (("plain_top1", plain), ("reranked_top1", reranked), ("change", reranked - plain))}}


def report(summary: dict) -> str:
    """The lines ``grasp-viz cv-rerank`` prints."""
    def counts(part: dict, fixed: int, broken: int) -> str:
        return f"{part['plain']} -> {part['reranked']} of {part['images']} ({fixed} fixed, {broken} broken)"

    lines = [f"fold {f['fold']}: " + "; ".join(
        f"{name} {counts(f[name], len(f[name]['fixed']), len(f[name]['broken']))}" for name in ("test", "validation"))
        for f in summary["folds"]]
    for name in ("test", "validation"):
        t = summary[name]
        lines.append(f"{name}, {len(summary['folds'])} folds: top-1 {100 * t['plain_top1']['mean']:.1f} -> "
                     f"{100 * t['reranked_top1']['mean']:.1f} ± {100 * t['reranked_top1']['std']:.1f} %, change "
                     f"{100 * t['change']['mean']:+.1f} ± {100 * t['change']['std']:.1f} points; "
                     f"{counts(t, t['fixed'], t['broken'])}, sign test p = {t['p']:.2f}")
    return "\n".join(lines)
