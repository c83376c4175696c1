"""What one browser tab looks at, and the pure logic the app draws from (no viser here).

A ``View`` holds a tab's choices (image, layers, thresholds, selection). The functions below
turn a ``Scored`` image and a ``View`` into what to draw, what a click hits and the summaries;
the app only draws their results.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grasp_viz.geometry import contains, grasp_from_opening, jaccard
from grasp_viz.matching import UNMATCHED
from grasp_viz.metric import ANGLE_THRESHOLD, JACCARD_THRESHOLD, TABLE_I_JACCARDS, is_correct
from grasp_viz.session import Entry, Scored

# Layer name -> (label, RGB colour); the order is the legend's.
LAYERS = {
    "gt_pos": ("GT positives (cpos)", (40, 200, 60)),
    "gt_neg": ("GT negatives (cneg)", (230, 40, 40)),
    "crop": ("network input crop", (250, 250, 250)),
    "grid": ("feature grid", (150, 150, 150)),
    "anchors": ("all oriented anchors", (90, 120, 255)),
    "cell_anchors": ("anchors of the chosen cell", (40, 80, 255)),
    "matched": ("matched anchors -> their GT", (0, 200, 220)),
    "predictions": ("predictions: correct / wrong", (250, 210, 0)),
}
WRONG = (255, 120, 0)  # predictions the metric scores wrong
TOP1 = (255, 0, 255)  # the top-1 prediction, drawn thicker
SELECTED = (255, 255, 255)
DEFAULT_LAYERS = {"gt_pos", "gt_neg", "crop", "predictions"}
FILTERS = ("all", "failures", "successes")


@dataclass
class View:
    """One tab's view state; every field is set by the tab's own controls."""

    index: int = 0  # position in the filtered list of ids
    filter: str = "all"
    layers: set[str] = field(default_factory=lambda: set(DEFAULT_LAYERS))
    score_threshold: float = 0.3
    top_k: int = 10
    jaccard_threshold: float = JACCARD_THRESHOLD
    angle_threshold: float = ANGLE_THRESHOLD
    cell: int | None = None  # flat cell index of the "chosen cell" layer
    selected: tuple[str, int] | None = None  # ("pred", anchor) | ("gt_pos", i) | ("gt_neg", i)
    teach: bool = False  # teaching overlays on
    teach_gt: int = 0  # the GT the teaching panel explains
    teach_k: int = 6  # anchor angles for the live re-matching
    teach_size: float = 54.0  # anchor size for the live re-matching
    step: int = 0  # walkthrough page
    mode: str = "inspect"  # "inspect": clicks select; "draw": a drag from jaw to jaw adds a grasp
    jaw: float = 20.0  # jaw size h of drawn grasps, px
    undo: dict[str, list] = field(default_factory=dict)  # image id -> earlier corrections snapshots
    redo: dict[str, list] = field(default_factory=dict)


def filtered_ids(entries: list[Entry], scored: dict[str, Scored], view: View) -> list[str]:
    """Ids shown under the tab's filter. Failures / successes need the image scored already
    (the app scores all images in the background); unscored ones are left out until then."""
    if view.filter == "all":
        return [e.id for e in entries]
    want = view.filter == "successes"
    return [e.id for e in entries if e.id in scored and e.pos is not None
            and top1_correct(scored[e.id], view) == want]


def shown_predictions(s: Scored, view: View) -> np.ndarray:
    """Anchor indices of the predictions to draw: best first, score >= threshold, at most top-k."""
    order = s.order[s.prediction.scores[s.order] >= view.score_threshold]
    return order[:view.top_k]


def top1_correct(s: Scored, view: View, jaccard_threshold: float | None = None, angle_threshold: float | None = None) -> bool:
    """The rectangle metric for the top-1 at the view's thresholds (or those given); an
    image without labels or without any prediction fails."""
    if s.jaccard.shape[1] == 0 or s.top1 is None:
        return False
    j = view.jaccard_threshold if jaccard_threshold is None else jaccard_threshold
    a = view.angle_threshold if angle_threshold is None else angle_threshold
    return bool(s.correct(j, a)[s.top1])


def cell_of_point(point, grid: tuple[int, int], matrix: np.ndarray, stride: int) -> int | None:
    """The flat cell index under an image pixel (``matrix``: image -> network input)."""
    x, y = matrix[:, :2] @ np.asarray(point, float) + matrix[:, 2]
    col, row = int(np.ceil(x / stride) - 1), int(np.ceil(y / stride) - 1)
    col, row = max(col, 0), max(row, 0)
    if not (0 <= x <= grid[1] * stride and 0 <= y <= grid[0] * stride):
        return None
    return row * grid[1] + col


def hit_test(point, layers: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[str, int] | None:
    """The drawn rectangle under ``point``: the smallest one that contains it.

    Args:
        layers: kind -> ``(grasps (N, 5), ids (N,))`` as drawn; ``ids`` are what the
            selection stores (anchor index for predictions, uid for labels, row for GT
            negatives).
    """
    best, best_area = None, np.inf
    for kind, (grasps, ids) in layers.items():
        inside = contains(grasps, point)
        for g, i in zip(grasps[inside], ids[inside]):
            if g[2] * g[3] < best_area:
                best, best_area = (kind, i.item() if isinstance(i, np.generic) else i), g[2] * g[3]
    return best


def fmt_grasp(g) -> str:
    return f"({g[0]:.1f}, {g[1]:.1f}, {g[2]:.1f}, {g[3]:.1f}, {g[4]:.1f}°)"


def details(s: Scored, entry: Entry, selected: tuple[str, int] | None) -> str:
    """Markdown for the selected rectangle."""
    if selected is None:
        return "Click a rectangle to see its details."
    kind, i = selected
    p = s.prediction
    if kind == "pred":
        if p.anchors is None:  # another detector's: no anchor behind it
            lines = [f"**Prediction** {i} (from the predictions file)", f"- score {p.scores[i]:.3f}",
                     f"- grasp (x, y, w, h, θ) {fmt_grasp(p.grasps[i])}"]
        else:
            lines = [f"**Prediction** (anchor {i})", f"- score {p.scores[i]:.3f}",
                     f"- grasp (x, y, w, h, θ) {fmt_grasp(p.grasps[i])}", f"- anchor {fmt_grasp(p.anchors[i])}",
                     "- offsets (tx, ty, tw, th, tθ) (" + ", ".join(f"{v:.3f}" for v in p.deltas[i]) + ")"]
        if s.jaccard.shape[1]:
            j = int(np.argmax(s.jaccard[i]))
            lines += [f"- best Jaccard {s.jaccard[i, j]:.3f} (GT {j}), smallest angle difference {s.angle[i].min():.1f}°"]
        return "\n".join(lines)
    grasps = entry.pos if kind == "gt_pos" else entry.neg
    lines = [f"**GT {'positive' if kind == 'gt_pos' else 'negative'} {i}**", f"- grasp {fmt_grasp(grasps[i])}"]
    if kind == "gt_pos":
        won = np.nonzero(s.matches == i)[0].tolist()
        landed = int(s.landed[i])
        lines.append(f"- lands on anchor {landed if landed != UNMATCHED else 'none (centre outside the grid)'}")
        lines.append(f"- matched anchor(s): {won if won else 'none (another GT nearer that anchor took it)'}")
    return "\n".join(lines)


def image_summary(s: Scored, entry: Entry, view: View) -> str:
    shown = shown_predictions(s, view)
    lines = [f"**{entry.id}**", f"- predictions shown: {len(shown)} (score ≥ {view.score_threshold:.2f}, top {view.top_k})"]
    if entry.pos is None:
        return "\n".join(lines + ["- no labels: predictions only"])
    top = s.top1
    lines.insert(1, f"- GTs: {len(entry.pos)} positive, {len(entry.neg)} negative")
    if top is None:
        return "\n".join(lines + ["- top-1: WRONG (no prediction)"])
    best = s.jaccard[top].max() if s.jaccard.shape[1] else 0.0
    lines.append(f"- top-1: {'correct' if top1_correct(s, view) else 'WRONG'} (score {s.prediction.scores[top]:.3f}, best Jaccard {best:.3f})")
    return "\n".join(lines)


def dataset_summary(entries: list[Entry], scored: dict[str, Scored], view: View,
                    unreadable: int = 0) -> tuple[str, dict]:
    """Markdown with Tables I and II at the tab's thresholds, and the data for two plots:
    accuracy against the Jaccard threshold, and the score histogram of correct vs wrong top-1s.
    ``unreadable`` images are counted and left out of every figure."""
    done = [e for e in entries if e.id in scored and e.pos is not None]
    skipped = f", {unreadable} unreadable and left out" if unreadable else ""
    if not done:
        return f"No labelled image scored yet{skipped}.", {}
    top = [scored[e.id] for e in done]

    def accuracy(j, a):
        return float(np.mean([top1_correct(s, view, j, a) for s in top]))

    row = " ".join(f"{100 * accuracy(j, view.angle_threshold):.1f}" for j in TABLE_I_JACCARDS)
    col = " ".join(f"{100 * accuracy(view.jaccard_threshold, a):.1f}" for a in (30.0, 25.0, 20.0, 15.0, 10.0))
    text = "\n".join([
        f"**Dataset** ({len(done)} of {len(entries)} images scored{skipped})",
        f"- top-1 accuracy at Jaccard > {view.jaccard_threshold:.2f}, angle < {view.angle_threshold:.0f}°: "
        f"**{100 * accuracy(view.jaccard_threshold, view.angle_threshold):.1f} %**",
        f"- Table I (angle < {view.angle_threshold:.0f}°), Jaccard > 20/25/30/35 %: {row}",
        f"- Table II (Jaccard > {view.jaccard_threshold:.2f}), angle < 30/25/20/15/10°: {col}",
    ])
    thresholds = np.linspace(0.1, 0.6, 11)
    ok = np.array([top1_correct(s, view) for s in top])
    scores = np.array([s.prediction.scores[s.top1] if s.top1 is not None else 0.0 for s in top])
    bins = np.linspace(0, 1, 11)
    plots = {
        "jaccard": (thresholds, np.array([100 * accuracy(j, view.angle_threshold) for j in thresholds])),
        "scores": (bins[:-1] + 0.05, np.histogram(scores[ok], bins)[0].astype(float),
                   np.histogram(scores[~ok], bins)[0].astype(float)),
    }
    return text, plots


REVIEW_PER_IMAGE = 3  # unlabelled candidates queued per image, best first


def unlabelled_candidates(s: Scored, labels: np.ndarray, rejected: np.ndarray, threshold: float,
                          jaccard_threshold: float = JACCARD_THRESHOLD, angle_threshold: float = ANGLE_THRESHOLD,
                          limit: int | None = REVIEW_PER_IMAGE) -> np.ndarray:
    """Anchor indices of confident predictions that no label covers (likely missing labels, the
    kind of failure in the paper's Fig. 5), best first: score >= ``threshold``, inside the
    input, not correct against any current label, not rejected before, and not overlapping a
    better candidate already chosen (Jaccard > 0.5)."""
    p = s.prediction
    order = s.order[(p.scores[s.order] >= threshold) & p.inside[s.order]]
    chosen: list[int] = []
    for a in order:
        g = p.grasps[a]
        if labels.size and is_correct(g, labels, jaccard_threshold, angle_threshold)[0]:
            continue
        if rejected.size and is_correct(g, rejected, 0.5, 15.0)[0]:
            continue
        if chosen and (jaccard(g[None], p.grasps[chosen]) > 0.5).any():
            continue
        chosen.append(int(a))
        if limit is not None and len(chosen) == limit:
            break
    return np.array(chosen, dtype=int)


def review_queue(scored: dict[str, Scored], labels: dict[str, np.ndarray], rejected: dict[str, np.ndarray],
                 threshold: float) -> list[tuple[str, int, float]]:
    """``(image id, anchor, score)`` across the scored images, highest score first."""
    queue = [(id, int(a), float(s.prediction.scores[a])) for id, s in scored.items() if id in labels
             for a in unlabelled_candidates(s, labels[id], rejected.get(id, np.zeros((0, 5))), threshold)]
    return sorted(queue, key=lambda item: -item[2])


HANDLES = ("p0", "p1", "centre", "jaw")  # drag handles of a selected label


def handle_points(grasp: np.ndarray) -> dict[str, np.ndarray]:
    """Where a label's handles sit: both jaws (the opening's ends), the centre, and the middle
    of a jaw edge (for the jaw size h)."""
    x, y, w, h, theta = grasp
    t = np.deg2rad(theta)
    u, v, c = np.array([np.cos(t), -np.sin(t)]), np.array([np.sin(t), np.cos(t)]), np.array([x, y])
    return {"p0": c - w / 2 * u, "p1": c + w / 2 * u, "centre": c, "jaw": c + h / 2 * v}


def edit_grasp(grasp: np.ndarray, handle: str, point) -> np.ndarray:
    """The label after dragging one of its handles to ``point``: a jaw moves that end of the
    opening (the other stays), the centre translates, the jaw handle sets h."""
    point = np.asarray(point, float)
    ends = handle_points(grasp)
    if handle == "p0":
        return grasp_from_opening(point, ends["p1"], grasp[3])
    if handle == "p1":
        return grasp_from_opening(ends["p0"], point, grasp[3])
    if handle == "centre":
        return np.array([*point, *grasp[2:]])
    t = np.deg2rad(grasp[4])
    h = 2 * abs(np.dot(point - grasp[:2], [np.sin(t), np.cos(t)]))
    return np.array([*grasp[:3], max(h, 1.0), grasp[4]])
