"""What one browser tab looks at, and the pure logic the app draws from (no viser here).

A ``View`` holds a tab's choices (image, layers, thresholds, selection). The functions below
turn a ``Scored`` image (every candidate) or the ``Result`` of each image (its top-1: the
filters and the dataset figures) and a ``View`` into what to draw, what a click hits and the
summaries; the app only draws their results.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grasp_viz.geometry import contains, directions, grasp_from_opening, jaccard
from grasp_viz.matching import UNMATCHED
from grasp_viz.metric import ANGLE_THRESHOLD, JACCARD_THRESHOLD, TABLE_I_JACCARDS, images_correct, is_correct
from grasp_viz.causes import CAUSES, cause_counts
from grasp_viz.session import Entry, Result, Scored, top1_result

# The Okabe & Ito (2008) colour-blind-safe palette (plus black and greys): distinct for the
# common colour-vision deficiencies, and each visible on Cornell's white table or on an object.
BLACK, GREY, LIGHT_GREY, WHITE = (0, 0, 0), (128, 128, 128), (200, 200, 200), (255, 255, 255)
ORANGE, SKY_BLUE, BLUISH_GREEN, YELLOW = (230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66)
BLUE, VERMILLION, REDDISH_PURPLE = (0, 114, 178), (213, 94, 0), (204, 121, 167)

# Layer name -> its checkbox label; the drawn styles of each are in STYLES.
LAYERS = {
    "gt_pos": "GT positives (cpos) and corrections",
    "gt_neg": "GT negatives (cneg)",
    "crop": "network input crop",
    "grid": "feature grid",
    "anchors": "all anchors",
    "cell_anchors": "chosen cell's anchors",
    "matched": "matched anchors → their GT",
    "predictions": "predictions",
}
# Drawn style -> (legend text, RGB colour, line width in screen px); the order is the legend's.
STYLES = {
    "gt_pos": ("GT positive (cpos)", BLUISH_GREEN, 2.5),
    "corrected": ("added or accepted label", REDDISH_PURPLE, 3.0),
    "gt_neg": ("GT negative (cneg)", VERMILLION, 2.0),
    "pred_ok": ("prediction, correct (or no labels)", SKY_BLUE, 2.0),
    "pred_wrong": ("prediction, wrong", ORANGE, 2.0),
    "top1_ok": ("top-1, correct", SKY_BLUE, 5.0),
    "top1_wrong": ("top-1, wrong", ORANGE, 5.0),
    "crop": ("network input crop", BLACK, 2.0),
    "grid": ("feature grid", GREY, 1.0),
    "anchors": ("all anchors", LIGHT_GREY, 1.0),
    "cell_anchors": ("chosen cell's anchors", BLUE, 2.5),
    "matched": ("matched anchor → its GT", YELLOW, 3.0),
    "selected": ("selected", WHITE, 4.0),  # over a black halo: visible on white too
}
# Model B's top-1 with --compare (the compare panel's legend). Their colours are those of two
# layers that are off by default (the chosen cell's anchors, the matched anchors).
COMPARE_STYLES = {
    "top1_b_ok": ("B's top-1, correct", BLUE, 3.5),
    "top1_b_wrong": ("B's top-1, wrong", YELLOW, 3.5),
}
DEFAULT_LAYERS = {"gt_pos", "gt_neg", "crop", "predictions"}
FILTERS = ("all", "failures", "successes")
CAUSE_FILTERS = tuple(f"failures: {cause}" for cause in CAUSES)  # causes.failure_cause
COMPARE_FILTERS = ("fixed by B", "broken by B", "both wrong")  # with a second model (serve --compare)
SCORE_BINS = np.linspace(0, 1, 11)  # the score histogram's bin edges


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
    selected: tuple[str, int] | None = None  # ("pred", anchor) | ("gt_pos", uid) | ("gt_neg", row)
    last_click: tuple[float, float] | None = None  # pixel of the last click: a repeat there cycles
    tab: str = "Browse"  # the side panel's tab on screen
    gallery: bool = False  # thumbnails of the filtered images in place of the image
    gallery_sort: str = "id"  # gallery.SORT_KEYS
    gallery_page: int = 0
    teach: bool = True  # teaching overlays on (drawn in the Teach tab only)
    teach_all: bool = False  # every teaching overlay, not only those of the walkthrough page
    teach_gt: int = 0  # the GT the teaching panel explains
    teach_k: int = 6  # anchor angles for the live re-matching
    teach_size: float = 54.0  # anchor size for the live re-matching
    step: int = 0  # walkthrough page
    mode: str = "inspect"  # "inspect": clicks select; "draw": a drag from jaw to jaw adds a grasp
    jaw: float = 20.0  # jaw size h of drawn grasps, px
    undo: dict[str, list] = field(default_factory=dict)  # image id -> earlier corrections snapshots
    redo: dict[str, list] = field(default_factory=dict)


def filters(compare: bool = False) -> tuple[str, ...]:
    """The filter dropdown's options: all, failures, successes, failures by cause, and with a
    second model the paired ones."""
    return FILTERS + CAUSE_FILTERS + (COMPARE_FILTERS if compare else ())


def filtered_ids(entries: list[Entry], results: dict[str, Result], view: View, comparison=None) -> list[str]:
    """Ids shown under the tab's filter, in dataset order, at the tab's thresholds. Every filter
    but "all" needs the image scored already (``results``: the session's top-1 per image; the
    app scores all images in the background); unscored ones are left out until then. The
    paired filters read ``comparison`` (``compare.Comparison``; none: nothing)."""
    j, a = view.jaccard_threshold, view.angle_threshold
    if view.filter == "all":
        return [e.id for e in entries]
    if view.filter in COMPARE_FILTERS:
        if comparison is None:
            return []
        lists = {"fixed by B": comparison.fixed, "broken by B": comparison.broken, "both wrong": comparison.both_wrong}
        return lists[view.filter](j, a)
    labelled = [e.id for e in entries if e.id in results and e.pos is not None]
    if view.filter in CAUSE_FILTERS:
        kind = view.filter.removeprefix("failures: ")
        return [id for id in labelled if (cause := results[id].cause(j, a)) is not None and cause.kind == kind]
    want = view.filter == "successes"
    return [id for id in labelled if results[id].correct(j, a) == want]


def shown_predictions(s: Scored, view: View) -> np.ndarray:
    """Anchor indices of the predictions to draw: best first, score >= threshold, at most top-k."""
    order = s.order[s.prediction.scores[s.order] >= view.score_threshold]
    return order[:view.top_k]


def top1_correct(s: Scored, view: View) -> bool:
    """The rectangle metric for the top-1 at the view's thresholds; an image without labels
    or without any prediction fails."""
    if s.jaccard.shape[1] == 0 or s.top1 is None:
        return False
    return bool(s.correct(view.jaccard_threshold, view.angle_threshold)[s.top1])


def cell_of_point(point, grid: tuple[int, int], matrix: np.ndarray, stride: int) -> int | None:
    """The flat cell index under an image pixel (``matrix``: image -> network input)."""
    x, y = matrix[:, :2] @ np.asarray(point, float) + matrix[:, 2]
    col, row = int(np.ceil(x / stride) - 1), int(np.ceil(y / stride) - 1)
    col, row = max(col, 0), max(row, 0)
    if not (0 <= x <= grid[1] * stride and 0 <= y <= grid[0] * stride):
        return None
    return row * grid[1] + col


SAME_SPOT = 3.0  # px: a click this close to the last one is a repeat, which cycles


def hits(point, layers: dict[str, tuple[np.ndarray, np.ndarray]]) -> list[tuple[str, object]]:
    """Every drawn rectangle under ``point``, in the order a repeated click cycles through them:
    predictions and labels before GT negatives, then the smallest first.

    Args:
        layers: kind -> ``(grasps (N, 5), ids (N,))`` as drawn; ``ids`` are what the
            selection stores (anchor index for predictions, uid for labels, row for GT
            negatives).
    """
    found = []
    for kind, (grasps, ids) in layers.items():
        inside = contains(grasps, point)
        found += [(kind == "gt_neg", g[2] * g[3], kind, i.item() if isinstance(i, np.generic) else i)
                  for g, i in zip(grasps[inside], ids[inside])]
    found.sort(key=lambda f: f[:2])
    return [(kind, i) for *_, kind, i in found]


def next_hit(under: list, selected, repeat: bool):
    """What a click selects among the rectangles ``under`` it: on a repeated click the one
    after the current selection (wrapping round), else the first."""
    if not under:
        return None
    if repeat and selected in under:
        return under[(under.index(selected) + 1) % len(under)]
    return under[0]


def parse_id(text: str, ids) -> str | None:
    """The image id a user typed: an id as it is, or a Cornell number in any spelling --
    "150", "0150", "pcd0150" -> "pcd0150". ``None`` when no image has it."""
    text = text.strip()
    if text in ids:
        return text
    digits = text[3:] if text.lower().startswith("pcd") else text
    if digits.isdigit() and f"pcd{int(digits):04d}" in ids:
        return f"pcd{int(digits):04d}"
    return None


def legend_html(styles: dict) -> str:
    """One compact legend: a swatch (as thick as the line) and the name of each style."""
    rows = "".join(
        f'<span style="display:inline-flex;align-items:center;margin:0 10px 2px 0;white-space:nowrap">'
        f'<span style="display:inline-block;width:16px;height:{max(2, round(width))}px;margin-right:4px;'
        f'background:rgb{colour};outline:1px solid #444"></span>{text}</span>'
        for text, colour, width in styles.values())
    return f'<div style="font-size:12px;line-height:1.4">{rows}</div>'


def retrain_progress(step: int, total: int, elapsed: float) -> str:
    """"step 40 / 150 · 0:32 elapsed · about 1:28 left", the time left from the mean step so far;
    after the last step, what the run does before it ends (``train.add_rerankers``: a minute or
    two of CPU for the verifier)."""
    def clock(seconds: float) -> str:
        minutes, seconds = divmod(int(round(seconds)), 60)
        return f"{minutes}:{seconds:02d}"
    left = "fitting the re-ranker and verifier" if step >= total else \
        f"about {clock(elapsed / step * (total - step))} left" if step else "time left: after the first step"
    return f"step {step} / {total} · {clock(elapsed)} elapsed · {left}"


def bar_outline(edges: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A histogram as the outline of its bars, ``(4B,)`` x and y, for a line plot filled to 0
    (viser's uPlot takes no JavaScript, so no bar path builder)."""
    width = np.diff(edges)
    x = np.stack([edges[:-1] + 0.1 * width, edges[:-1] + 0.1 * width, edges[1:] - 0.1 * width,
                  edges[1:] - 0.1 * width], 1).reshape(-1)
    y = np.stack([np.zeros_like(counts), counts, counts, np.zeros_like(counts)], 1).reshape(-1).astype(float)
    return x, y


def fmt_grasp(g) -> str:
    return f"({g[0]:.1f}, {g[1]:.1f}, {g[2]:.1f}, {g[3]:.1f}, {g[4]:.1f}°)"


def provenance(label) -> str:
    """Where a label comes from, as Details says it."""
    if label.source == "original":
        return f"original (cpos row {label.uid[1:]})"
    when = f", {label.time}" if label.time else ""
    if label.source == "accepted":
        score = f", score {label.score:.3f}" if label.score is not None else ""
        return f"accepted prediction of {label.model or 'a model'}{score}{when}"
    edited = label.entry.get("edited_from") if label.entry else None
    return ("added by hand" if edited is None else f"edited copy of cpos row {edited}") + when


def details(s: Scored | None, entry: Entry | None, selected: tuple[str, int] | None, label=None,
            under: tuple[int, int] | None = None) -> str:
    """Markdown for the selected rectangle (``("gt_pos", row)`` for a label, with its
    ``label`` for the provenance); ``under``: (its place, how many) among the rectangles
    under the click, which a repeated click cycles through."""
    if selected is None:
        return "Click a rectangle to see its details; click again on the same spot for the next one under it."
    kind, i = selected
    p = s.prediction
    cycle = f" — {under[0]} of {under[1]} under the click (click again for the next)" if under and under[1] > 1 else ""
    if kind == "pred":
        if p.anchors is None:  # another detector's: no anchor behind it
            lines = [f"**Selected: prediction** {i} (from the predictions file){cycle}", f"- score {p.scores[i]:.3f}",
                     f"- grasp (x, y, w, h, θ) {fmt_grasp(p.grasps[i])}"]
        else:
            lines = [f"**Selected: prediction** (anchor {i}){cycle}", f"- score {p.scores[i]:.3f}",
                     f"- grasp (x, y, w, h, θ) {fmt_grasp(p.grasps[i])}", f"- anchor {fmt_grasp(p.anchors[i])}",
                     "- offsets (tx, ty, tw, th, tθ) (" + ", ".join(f"{v:.3f}" for v in p.deltas[i]) + ")"]
        if s.jaccard.shape[1]:
            j = int(np.argmax(s.jaccard[i]))
            lines += [f"- best Jaccard {s.jaccard[i, j]:.3f} (GT {j}), smallest angle difference {s.angle[i].min():.1f}°"]
        return "\n".join(lines)
    grasps = entry.pos if kind == "gt_pos" else entry.neg
    lines = [f"**Selected: GT {'positive' if kind == 'gt_pos' else 'negative'} {i}**{cycle}", f"- grasp {fmt_grasp(grasps[i])}"]
    if kind == "gt_pos":
        if label is not None:
            lines.append(f"- {provenance(label)}")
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
    cause = top1_result(s.prediction, entry.pos).cause(view.jaccard_threshold, view.angle_threshold)
    if cause is not None:
        lines.append(f"- why: {cause.text}")
    return "\n".join(lines)


def dataset_summary(entries: list[Entry], results: dict[str, Result], view: View,
                    unreadable: int = 0) -> tuple[str, dict]:
    """Markdown with Tables I and II at the tab's thresholds, and the data for two plots:
    accuracy against the Jaccard threshold, and the score histogram of correct vs wrong top-1s;
    the failures by cause (``causes.failure_cause``). ``results``: the session's top-1 per scored
    image. ``unreadable`` images are counted and left out of every figure."""
    done = [e for e in entries if e.id in results and e.pos is not None]
    skipped = f", {unreadable} unreadable and left out" if unreadable else ""
    if not done:
        return f"No labelled image scored yet{skipped}.", {}
    top = [results[e.id] for e in done]
    overlaps = [r.overlap for r in top]

    def accuracy(j, a):
        return float(np.mean(images_correct(overlaps, j, a)))

    ok = images_correct(overlaps, view.jaccard_threshold, view.angle_threshold)
    row = " ".join(f"{100 * accuracy(j, view.angle_threshold):.1f}" for j in TABLE_I_JACCARDS)
    col = " ".join(f"{100 * accuracy(view.jaccard_threshold, a):.1f}" for a in (30.0, 25.0, 20.0, 15.0, 10.0))
    text = "\n".join([
        f"**Dataset** ({len(done)} of {len(entries)} images scored{skipped})",
        f"- top-1 accuracy at Jaccard > {view.jaccard_threshold:.2f}, angle < {view.angle_threshold:.0f}°: "
        f"**{100 * accuracy(view.jaccard_threshold, view.angle_threshold):.1f} %**",
        f"- Table I (angle < {view.angle_threshold:.0f}°), Jaccard > 20/25/30/35 %: {row}",
        f"- Table II (Jaccard > {view.jaccard_threshold:.2f}), angle < 30/25/20/15/10°: {col}",
        "- failures by cause: " + ", ".join(f"{kind} {n}" for kind, n in cause_counts(
            r.cause(view.jaccard_threshold, view.angle_threshold)
            for r, right in zip(top, ok) if not right).items()),
    ])
    thresholds = np.linspace(0.1, 0.6, 11)
    scores = np.array([0.0 if r.top1 is None else r.score for r in top])
    bins = SCORE_BINS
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
    x, y, w, h, _ = grasp
    (u, v), c = directions(np.asarray(grasp, float)), np.array([x, y])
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
    h = 2 * abs(np.dot(point - grasp[:2], directions(np.asarray(grasp, float))[1]))
    return np.array([*grasp[:3], max(h, 1.0), grasp[4]])
