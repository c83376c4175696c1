"""A second stage that re-ranks each image's best candidates (not the paper's; issue 12).

Why: the paper's score P(graspable) is trained on anchor matching (Sec. III-C: the GT centre in
the anchor's cell, its angle in the anchor's bin), while the benchmark takes the top-1 under
another rule (Jaccard > 25 %, angle < 30 deg). In the cross-validation the right grasp is
among the 3 best candidates for 96-98 % of held-out images and at the top for 78-83 %. A linear
score of a few features of the ``K`` best candidates, fitted listwise on the training images'
own candidates with the benchmark's rule as the label, picks among them. The models
rank their own training images about as well as held-out ones (model card), so those
candidates show the same kind of errors.

    reranker = fit_on(detector, items)  # grasp-viz train, at its end: stored in the checkpoint
    ranked = rerank(prediction, image_size, reranker)  # Detector.predict: Prediction.ranked

It was fitted on plain scores of the centre crop: ``Detector`` does not apply it to
test-time-augmentation votes or to full-image inputs. ``crossval.measure_reranker``
(``grasp-viz cv-rerank RUN``) scores it on a cross-validation's folds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from grasp_viz.metric import agree_first, is_correct

K = 10  # candidates re-ranked per image: the right grasp is among the 10 best for ~100 %
POOL = 20  # the cluster feature counts agreement among this many best candidates
L2 = 1e-2  # weight of the ridge penalty on the mean listwise loss (standardised features)
FEATURES = ("logit", "rank", "cluster", "log_w", "log_h", "log_aspect", "abs_t_theta", "abs_tx", "abs_ty",
            "centre_distance", "gap")


def candidates(prediction) -> np.ndarray:
    """``(P,)`` indices of a ``detector.Prediction``'s ``POOL`` best candidates by score inside
    the network input, best first (of all candidates where none is inside, as
    ``Prediction.top1`` falls back)."""
    order = prediction.score_order()
    inside = order[prediction.inside[order]]
    return inside[:POOL] if len(inside) else order[:POOL]


def features(prediction, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The ``K`` best candidates of one image and their features (``FEATURES``).

    cluster: the sum of the scores of the ``POOL`` best candidates that agree with this one
    (``metric.agree_first``, the TTA rule: Jaccard > 0.5 and angle < 15 deg; itself included); the
    offsets are eq. (2)'s raw ``t``; centre_distance: from the image centre (the centre crop's),
    in units of 160 px; gap: the best score minus this one's.

    Returns:
        ``(K',)`` candidate indices, best first, and ``(K', F)`` float64 (K' <= K).
    """
    pool = candidates(prediction)
    top = pool[:K]
    grasps, scores, deltas = prediction.grasps[top], prediction.scores[top], prediction.deltas[top]
    cluster = agree_first(prediction.grasps[pool], len(top)) @ prediction.scores[pool]  # (K',): top is pool[:K]
    h, w = image_size
    centre = grasps[:, :2] - np.array([(w - 1) / 2, (h - 1) / 2])
    p = np.clip(scores, 1e-6, 1 - 1e-6)
    columns = [np.log(p / (1 - p)), np.arange(len(top)), cluster, np.log(grasps[:, 2]), np.log(grasps[:, 3]),
               np.log(grasps[:, 2] / grasps[:, 3]), np.abs(deltas[:, 4]), np.abs(deltas[:, 0]), np.abs(deltas[:, 1]),
               np.linalg.norm(centre, axis=1) / 160, scores[0] - scores]
    return top, np.stack(columns, axis=1).astype(np.float64)


@dataclass(frozen=True)
class Reranker:
    """A linear score of standardised features, ``(F,)`` mean, std and weights: the softmax
    of the scores over an image's candidates is the chance that each is the right one."""

    mean: np.ndarray
    std: np.ndarray
    weights: np.ndarray

    def logits(self, x: np.ndarray) -> np.ndarray:
        """``(N, F)`` features -> ``(N,)`` scores (softmax logits over one image's candidates)."""
        return (x - self.mean) / self.std @ self.weights

    def to_json(self) -> dict:
        """What a checkpoint stores (plain lists and floats: ``torch.load(weights_only=True)``
        reads them), with the feature names it was fitted on."""
        return {"features": list(FEATURES), **{k: np.asarray(v).tolist() for k, v in asdict(self).items()}}

    @classmethod
    def from_json(cls, data, where) -> "Reranker":
        """``to_json``'s dict back, checked; anything else is a ValueError naming ``where``."""
        def refuse(why: str) -> ValueError:
            return ValueError(f"{where} has a re-ranker that {why}")

        if not isinstance(data, dict) or set(data) != {"features", "mean", "std", "weights"}:
            raise refuse("is not a dict of features, mean, std and weights")
        if data["features"] != list(FEATURES):
            raise refuse(f"was fitted on the features {data['features']}, this grasp-viz computes {list(FEATURES)}")
        try:
            arrays = [np.asarray(data[key], dtype=np.float64) for key in ("mean", "std", "weights")]
        except (TypeError, ValueError) as error:
            raise refuse(f"holds something other than numbers ({error})") from error
        if any(a.shape != (len(FEATURES),) for a in arrays):
            raise refuse(f"does not have {len(FEATURES)} numbers each for mean, std and weights")
        if not all(np.isfinite(a).all() for a in arrays) or (arrays[1] <= 0).any():
            raise refuse("holds a non-finite number or a std that is not positive")
        return cls(*arrays)


def fit(per_image: list[np.ndarray], labels: list[np.ndarray]) -> Reranker:
    """Fit on the candidates of the training images: ``per_image[i]`` ``(K_i, F)`` features,
    ``labels[i]`` ``(K_i,)`` bool (passes the metric against that image's GTs).

    Listwise: the loss is, per image with a right candidate, the cross-entropy of the softmax
    of its candidates' scores against the uniform distribution over its right ones (the top-1
    is one pick per image, not a yes/no per candidate), plus ``L2`` on the weights; features
    standardised over all candidates. An image with none right teaches no order and is left
    out; with none anywhere, every weight is 0 (the plain order). Deterministic (LBFGS from
    zero, float64).
    """
    x = np.concatenate(per_image) if per_image else np.zeros((0, 0))
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(x) != sum(len(y) for y in labels) or not len(x):
        raise ValueError(f"expected candidates with {len(FEATURES)} features and one label each")
    mean, std = x.mean(0), x.std(0) + 1e-9
    lists = [(torch.from_numpy((f - mean) / std), torch.from_numpy(y / y.sum()))
             for f, y in zip(per_image, (np.asarray(y, np.float64) for y in labels)) if y.sum() > 0]
    w = torch.zeros(len(FEATURES), dtype=torch.float64, requires_grad=True)
    if lists:
        optimizer = torch.optim.LBFGS([w], max_iter=500, line_search_fn="strong_wolfe")

        def closure():
            optimizer.zero_grad()
            loss = sum(-(target * torch.log_softmax(f @ w, 0)).sum() for f, target in lists) / len(lists) \
                + L2 * (w ** 2).sum()
            loss.backward()
            return loss

        optimizer.step(closure)
    return Reranker(mean, std, w.detach().numpy())


def fit_on(detector, items) -> Reranker | None:
    """A re-ranker for ``detector`` (a ``detector.Detector`` without test-time augmentation),
    fitted on the candidates of ``items`` (``data.Item``: images and their GTs) as it predicts
    them on the centre crop; ``None`` without an item."""
    if detector.tta:
        raise ValueError("the re-ranker is fitted on plain scores, not on test-time-augmentation votes")
    per_image, labels = [], []
    for item in items:
        prediction = detector.predict(item.image)
        top, x = features(prediction, item.image.shape[:2])
        per_image.append(x)
        labels.append(is_correct(prediction.grasps[top], item.grasps))  # the benchmark's rule is the label
    return fit(per_image, labels) if per_image else None


def scored(prediction, image_size: tuple[int, int], reranker: Reranker) -> tuple[np.ndarray, np.ndarray]:
    """``(K',)`` a ``detector.Prediction``'s ``K`` best candidates (``features``) ordered by the
    re-ranker's logit, best first (ties: the plain order), and ``(K',)`` their logits in that
    order; ``Prediction.order`` puts the others after them."""
    top, x = features(prediction, image_size)
    logits = reranker.logits(x)
    order = np.argsort(-logits, kind="stable")
    return top[order], logits[order]


def rerank(prediction, image_size: tuple[int, int], reranker: Reranker) -> np.ndarray:
    """``scored``'s order alone."""
    return scored(prediction, image_size, reranker)[0]
