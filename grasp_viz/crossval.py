"""k-fold cross-validation: for each fold, train on the others and score the held-out one.

    grasp-viz cv --dataset ../shared/data/cornell --split object --iterations 300 --out runs/cv-object

Model selection inside a fold uses the validation part of its training folds (``train.py``);
the test fold is scored once, at the end, with the paper's protocol. The summary gives the
Table I row and Table II column as mean and standard deviation over folds.

Two runs on the same folds (a lever against the baseline, one training seed each) are paired
image by image with ``pair_folds`` (``grasp-viz cv-compare A B``): per fold B - A and the
images B fixes and breaks, and an exact sign test over the discordant images
(``compare.sign_test``); several pairs (one per seed) are pooled over all their folds.

``measure_reranker`` (``grasp-viz cv-rerank RUN``) fits the re-ranker (``rerank.py``) and the
verifier (``verify.py``) on each fold's training images and pairs the re-ranked top-1 with the
plain one, and the verified with the re-ranked, the same way; with ``lever`` (``--verifier-crops``,
``--pick``, ``--rerank-weight``) it also pairs a variant of the verifier's pick with the verified one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from grasp_viz.causes import CAUSES
from grasp_viz.compare import sign_test
from grasp_viz.cornell import atomic_write_text, open_cornell
from grasp_viz.data import cornell_items, trained_count
from grasp_viz.detector import Detector, read_checkpoint
from grasp_viz.evaluate import evaluate_items
from grasp_viz.metric import is_correct
from grasp_viz.rerank import fit_on, scored
from grasp_viz.verify import PICK, fit, fitting_set, verified
from grasp_viz.train import TrainConfig, saved_run, split_ids, train_or_resume


def cross_validate(cfg: TrainConfig, folds: list[int] | None = None, init_folds: Path | None = None) -> dict:
    """Train and score each fold (all of them by default); writes ``cfg.out/summary.json``.

    ``init_folds``: an earlier cross-validation on the same folds; each fold fine-tunes its
    model, ``init_folds/fold<F>/last.pt`` (e.g. a run with the crops, then on the full images
    alone), where ``cfg.init`` would start every fold from one checkpoint.

    Each fold is scored twice: with the checkpoint kept by validation (``best.pt``, the
    summary's top level) and with the last step's weights (``summary["last_step"]``), so the
    effect of model selection on a small validation part is measured, not assumed; with
    ``cfg.ema``, a third time with the averaged weights (``summary["ema"]``); and where the last
    step holds a re-ranker (every run fits one and a verifier, ``train.add_rerankers``), once more without them,
    in the paper's order (``summary["plain"]``). A long
    cross-validation may span days: call it again with the same settings and each fold that
    finished is scored without training, a cut one resumes (``train_or_resume``); the summary is
    rewritten after every fold. It keeps the folds an earlier call scored into ``cfg.out`` and
    this one does not (``cv --only 3 4`` after a cut ``cv``), so it covers every fold on disk.

    The last step is also scored on the fold's own training images of ``cfg.dataset`` (not the
    crops or extra roots): ``summary["last_step"]["fit"]``. A model that misses as many of the
    images it trained on as of its test fold underfits; one that gets them all and misses test
    images overfits.

    The last step (and the EMA) is scored on the fold's validation part too, per image: each
    of their per-fold results holds it as ``validation``. A rule written before two runs, to
    choose between them, pairs them there (``pair_folds(..., part="validation")``), so that
    no test fold chooses. Calling a finished run's command again adds it to an older summary.

    Raises:
        ValueError: a fold's folder in ``cfg.out`` holds a run with other settings; a fold's
            starting checkpoint trained on images of its test fold, or does not say what it
            trained on (``held_out``).
    """
    data = open_cornell(cfg.dataset)
    folds = list(folds) if folds is not None else list(range(cfg.folds))
    if init_folds is not None and cfg.init is not None:
        raise ValueError("give --init (one checkpoint for every fold) or --init-folds (each fold its own), not both")
    for fold in folds:  # refused before minutes of training, not at its fold
        fold_cfg = _fold_cfg(cfg, fold, init_folds)
        saved_run(fold_cfg)  # another run's folder
        if fold_cfg.init is not None:
            held_out(fold_cfg.init, cornell_items(data, split_ids(fold_cfg, data.ids)[2]), fold)
    scored = _earlier_folds(cfg, folds, init_folds)  # {fold: {"kept", "last", "fit"[, "ema"]}}
    for fold in folds:
        fold_cfg = _fold_cfg(cfg, fold, init_folds)
        checkpoint = train_or_resume(fold_cfg)
        train_ids, val_ids, test_ids = split_ids(fold_cfg, data.ids)
        test_items = cornell_items(data, test_ids)
        paths = {"kept": checkpoint, "last": fold_cfg.out / "last.pt"} | ({"ema": fold_cfg.out / "ema.pt"} if cfg.ema > 0 else {})
        loaded = {path: Detector.load(path) for path in paths.values()}  # best.pt may be last.pt: load it once
        detectors = {name: loaded[path] for name, path in paths.items()}
        if detectors["last"].ranked_input():  # the last step in the paper's order too: the network's
            # own ranking, which the re-ranker and verifier (rerank.py, verify.py, not the paper's) change
            detectors["plain"] = Detector.load(paths["last"], rerank=False)
        # where the fold trained (train.machine): a rerun repeats bit for bit only on the same machine
        machine = detectors["last"].meta.get("machine")
        entry = {name: {**evaluate_items(detector, test_items).to_json(), "fold": fold, "machine": machine}
                 for name, detector in detectors.items()}
        if val_ids:  # the last step, plain and the EMA on the validation part, per image: what a rule
            # that chooses between two runs reads (cv-compare --part validation), as the test folds may not
            val_items = cornell_items(data, val_ids)
            for name in entry.keys() - {"kept"}:  # the kept checkpoint was chosen on this part
                entry[name]["validation"] = evaluate_items(detectors[name], val_items).to_json()
        entry["fit"] = evaluate_items(detectors["last"], cornell_items(data, train_ids)).accuracy
        scored[fold] = entry
        print(f"fold {fold}: {len(test_items)} test images, top-1 {100 * entry['kept']['accuracy']:.1f} % "
              f"(last step: {100 * entry['last']['accuracy']:.1f} %"
              + (f", in the paper's order: {100 * entry['plain']['accuracy']:.1f} %" if "plain" in entry else "")
              + (f", EMA: {100 * entry['ema']['accuracy']:.1f} %" if "ema" in entry else "")
              + f"; last step on its {len(train_ids)} training images: {100 * entry['fit']:.1f} %)", flush=True)
        summary = _summary(cfg.split, scored)
        # after each fold: readable midway; atomic, as the next call reads the earlier folds from it
        atomic_write_text(cfg.out / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary


def _fold_cfg(cfg: TrainConfig, fold: int, init_folds: Path | None = None) -> TrainConfig:
    """One fold's run: its own folder ``cfg.out/fold<F>``, from ``init_folds/fold<F>/last.pt``
    where given."""
    init = init_folds / f"fold{fold}" / "last.pt" if init_folds is not None else cfg.init
    return replace(cfg, fold=fold, out=cfg.out / f"fold{fold}", init=init)


def held_out(init: Path, test_items: list, fold: int) -> None:
    """Refuse a starting checkpoint that trained on images of the test fold (by their pixels,
    the checkpoint's ``trained_on``): its fold's scores would not be held out. ``--init-folds``
    from a run on other folds (another ``--seed`` or ``--split``) would be such a leak."""
    checkpoint = read_checkpoint(init)
    if "trained_on" not in checkpoint:
        raise ValueError(f"{init} does not list the images it trained on (an earlier grasp-viz wrote it): "
                         f"fold {fold}'s scores could not be told held out")
    seen = trained_count(checkpoint["trained_on"], [item.image for item in test_items])
    if seen:
        raise ValueError(f"{init} trained on {seen} of fold {fold}'s {len(test_items)} test images: its scores "
                         "would not be held out; start from a model that never saw them (for --init-folds, a run "
                         "with the same --split, --folds and --seed)")


def _earlier_folds(cfg: TrainConfig, folds: list[int], init_folds: Path | None = None) -> dict[int, dict]:
    """The folds other than ``folds`` that ``cfg.out/summary.json`` holds, per fold as
    ``cross_validate`` scores them; checked up front against the settings of their runs' saved
    checkpoints, so that no fold is trained into a folder of another run."""
    path = cfg.out / "summary.json"
    if not path.exists():
        return {}
    old = read_summary(path)
    if not {"folds", "fit"} <= old["last_step"].keys():
        raise ValueError(f"{path}: written by an earlier grasp-viz (no per-fold fit): run all folds to rewrite it")
    fits = dict(zip(old["last_step"]["folds"], old["last_step"]["fit"]["per_fold"]))
    parts = {"kept": old, "last": old["last_step"]} | {name: old[name] for name in ("ema", "plain") if name in old}
    earlier = {}
    for fold in sorted(fits.keys() - set(folds)):
        if saved_run(_fold_cfg(cfg, fold, init_folds)) is None:
            print(f"{path}: fold {fold}'s run is gone from {cfg.out}: dropped from the summary", flush=True)
            continue
        earlier[fold] = {name: next(r for r in part["per_fold"] if r["fold"] == fold) for name, part in parts.items()}
        earlier[fold]["fit"] = fits[fold]
    return earlier


def _summary(split: str, scored: dict[int, dict]) -> dict:
    """``summary.json``'s content from the folds' scores, in fold order (``cross_validate``)."""
    entries = [scored[fold] for fold in sorted(scored)]
    fit = [e["fit"] for e in entries]
    summary = {"split": split, **_summarise([e["kept"] for e in entries]),
               "last_step": {**_summarise([e["last"] for e in entries]),
                             "fit": {"per_fold": fit, "mean": float(np.mean(fit)), "std": float(np.std(fit))}}}
    for name in ("ema", "plain"):  # where every fold has it (an older summary's folds may not)
        if all(name in e for e in entries):
            summary[name] = _summarise([e[name] for e in entries])
    return summary


def _summarise(results: list[dict]) -> dict:
    """The folds' results and, per metric threshold, their mean and standard deviation."""
    summary = {"folds": [r["fold"] for r in results], "per_fold": results}
    for table in ("table_i_jaccard_at_30deg", "table_ii_angle_at_25pct", "top_k"):
        summary[table] = {key: {"mean": float(np.mean([r[table][key] for r in results])),
                                "std": float(np.std([r[table][key] for r in results]))}
                          for key in results[0][table]}
    return summary


def report(summary: dict) -> str:
    def row(part, table):
        return "  ".join(f"{k}: {100 * v['mean']:.1f} ± {100 * v['std']:.1f}" for k, v in part[table].items())

    lines = [f"{summary['split']}-wise, folds {summary['folds']}"]
    parts = [("kept by validation", summary), ("last step", summary["last_step"])]
    parts += [(title, summary[name]) for name, title in (("plain", "last step in the paper's order (no re-ranker)"),
                                                          ("ema", "weight average (EMA)")) if name in summary]
    for title, part in parts:
        lines += [f"{title}:",
                  f"  Table I  (angle < 30 deg), Jaccard >  {row(part, 'table_i_jaccard_at_30deg')}",
                  f"  Table II (Jaccard > 25 %), angle <    {row(part, 'table_ii_angle_at_25pct')}",
                  f"  a right grasp among the best          {row(part, 'top_k')}"]
        if all("causes" in r for r in part["per_fold"]):  # (a fold scored by an older grasp-viz may lack them)
            counts = {kind: sum(r["causes"].get(kind, 0) for r in part["per_fold"]) for kind in CAUSES}
            lines.append(f"  failures by cause, folds summed ({sum(counts.values())}): "
                         + ", ".join(f"{kind} {n}" for kind, n in counts.items()))
    fit = summary["last_step"]["fit"]
    lines.append(f"last step on its own training images: top-1 {100 * fit['mean']:.1f} ± {100 * fit['std']:.1f} "
                 f"(per fold {', '.join(f'{100 * f:.1f}' for f in fit['per_fold'])})")
    parts = [r.get("validation") for r in summary["last_step"]["per_fold"]]
    if all(parts):  # every fold had a validation part
        right = [sum(image["correct"] for image in part["per_image"]) for part in parts]
        sizes = [part["images"] for part in parts]
        lines.append(f"last step on the validation parts: {sum(right)} of {sum(sizes)} images "
                     f"(per fold {', '.join(f'{r} of {n}' for r, n in zip(right, sizes))})")
    return "\n".join(lines)


# --- two runs paired fold by fold ----------------------------------------------------------

# Which scoring of a summary to pair: the last step, the checkpoint kept by validation (the
# summary's top level), the last step without its re-ranker or the weight average; and on which
# images: the test folds, or the validation parts (the images a rule that chooses between two runs
# may read).
CHECKPOINTS = {"last": "the last step", "kept": "kept by validation",
               "plain": "the last step in the paper's order (no re-ranker)", "ema": "the weight average (EMA)"}
PARTS = {"test": "the test folds", "validation": "the validation parts"}


def read_summary(path) -> dict:
    """The ``summary.json`` that ``cross_validate`` wrote, given it or its run's folder.

    Raises:
        OSError: the file cannot be read (it names the file).
        ValueError: not JSON (naming the file and line) or not a cv summary.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "summary.json"
    text = path.read_text()
    try:
        summary = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: line {error.lineno}: not JSON ({error.msg})") from error
    if not isinstance(summary, dict) or not {"split", "per_fold", "last_step"} <= summary.keys():
        raise ValueError(f"{path}: not a grasp-viz cv summary (no split, per_fold and last_step)")
    return summary


@dataclass(frozen=True)
class FoldPair:
    """One test fold scored by runs A and B: their top-1 (fractions), the images B fixes
    (A wrong, B right) and breaks (A right, B wrong), and whether the two trained on the same
    machine (``train.machine``; None where a run's summary does not say, an older grasp-viz)."""

    fold: int
    images: int
    a: float
    b: float
    fixed: list[str]
    broken: list[str]
    same_machine: bool | None = None


def pair_folds(a: dict, b: dict, checkpoint: str = "last", names: tuple[str, str] = ("A", "B"),
               part: str = "test") -> list[FoldPair]:
    """The folds both ``read_summary`` dicts scored, paired image by image, in fold order.

    ``checkpoint``: a key of ``CHECKPOINTS``; ``part``: a key of ``PARTS``. Raises ValueError
    (naming ``names``) when the runs are of different splits, share no fold, or a shared fold
    has other images; or, on the validation parts, for the checkpoint chosen on them or a run
    that has no per-image validation results.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, not {checkpoint!r}")
    if part not in PARTS:
        raise ValueError(f"part must be one of {', '.join(PARTS)}, not {part!r}")
    if part == "validation" and checkpoint == "kept":
        raise ValueError("the checkpoint kept by validation was chosen on the validation parts: "
                         "pair the last step or the EMA there")
    if a["split"] != b["split"]:
        raise ValueError(f"{names[0]} is {a['split']}-wise and {names[1]} {b['split']}-wise: not the same folds")

    def per_fold(summary: dict, name: str) -> dict[int, tuple[dict[str, bool], dict | None]]:
        """Per fold: each image's correctness, and the machine the fold trained on."""
        scoring = summary if checkpoint == "kept" else summary.get("last_step" if checkpoint == "last" else checkpoint)
        if scoring is None:
            raise ValueError(f"{name} did not score {CHECKPOINTS[checkpoint]} " + (
                "(a run without --ema)" if checkpoint == "ema" else
                "(a run without a re-ranker, or scored by an older grasp-viz: run its grasp-viz cv command again, "
                "which scores the finished folds without training them)"))
        try:
            if any("per_image" not in result for result in scoring["per_fold"]):
                raise ValueError(f"{name} has no per-image results (written by an older grasp-viz)")
            if part == "validation" and any("validation" not in result for result in scoring["per_fold"]):
                raise ValueError(f"{name} has no per-image validation results (a run without a validation part, or "
                                 "written by an older grasp-viz: run its grasp-viz cv command again, which scores "
                                 "the finished folds without training them)")
            return {int(result["fold"]): ({str(image["id"]): bool(image["correct"]) for image in
                                           (result if part == "test" else result["validation"])["per_image"]},
                                          result.get("machine")) for result in scoring["per_fold"]}
        except (KeyError, TypeError, AttributeError) as error:  # a summary edited by hand, or another file
            raise ValueError(f"{name} is not a grasp-viz cv summary: its folds' per-image results are malformed "
                             f"({type(error).__name__}: {error})") from error

    folds_a, folds_b = per_fold(a, names[0]), per_fold(b, names[1])
    shared = sorted(folds_a.keys() & folds_b.keys())
    if not shared:
        raise ValueError(f"{names[0]} scored folds {sorted(folds_a)} and {names[1]} folds {sorted(folds_b)}: none in common")
    pairs = []
    for fold in shared:
        (x, there), (y, here) = folds_a[fold], folds_b[fold]
        if x.keys() != y.keys():
            raise ValueError(f"fold {fold}: {names[0]} and {names[1]} scored other {part} images "
                             f"({len(x.keys() - y.keys())} and {len(y.keys() - x.keys())} not in the other): "
                             "other --folds, --objects or --seed")
        ids = sorted(x)
        pairs.append(FoldPair(fold, len(ids), float(np.mean([x[i] for i in ids])), float(np.mean([y[i] for i in ids])),
                              [i for i in ids if y[i] and not x[i]], [i for i in ids if x[i] and not y[i]],
                              None if there is None or here is None else there == here))
    return pairs


def pooled(pairs: list[FoldPair]) -> dict:
    """Folds of one or more pairs of runs together: the means of A and B over the folds (as the
    5-fold figures are), B - A per fold, folds up and down, and the sign test of all the images
    fixed against all broken."""
    differences = [p.b - p.a for p in pairs]
    fixed, broken = sum(len(p.fixed) for p in pairs), sum(len(p.broken) for p in pairs)
    return {"folds": len(pairs), "a": float(np.mean([p.a for p in pairs])), "b": float(np.mean([p.b for p in pairs])),
            "difference": float(np.mean(differences)), "difference_std": float(np.std(differences)),
            "up": sum(d > 0 for d in differences), "down": sum(d < 0 for d in differences),
            "fixed": fixed, "broken": broken, "p_value": sign_test(fixed, broken)}


def pairs_report(runs: list[tuple[str, str, list[FoldPair]]], checkpoint: str = "last", part: str = "test") -> str:
    """What ``grasp-viz cv-compare`` prints: each pair of runs fold by fold with its total,
    then, for several pairs, all their folds pooled."""

    def total(label: str, pairs: list[FoldPair]) -> str:
        t = pooled(pairs)
        return (f"{label}: A {100 * t['a']:.1f} %  B {100 * t['b']:.1f} %  B - A {100 * t['difference']:+.1f} "
                f"± {100 * t['difference_std']:.1f} points; folds up {t['up']}, down {t['down']}; "
                f"fixed {t['fixed']}, broken {t['broken']}, sign test p = {t['p_value']:.2f}")

    lines = [f"top-1 of {CHECKPOINTS[checkpoint]} on {PARTS[part]}, paired image by image"]
    for name_a, name_b, pairs in runs:
        lines += [f"A {name_a}", f"B {name_b}"]
        lines += [f"  fold {p.fold}: A {100 * p.a:5.1f} %  B {100 * p.b:5.1f} %  B - A {100 * (p.b - p.a):+6.1f}  "
                  f"(fixed {len(p.fixed)}, broken {len(p.broken)} of {p.images})"
                  + ("  trained on other machines" if p.same_machine is False else "") for p in pairs]
        lines.append(total(f"  {len(pairs)} fold{'s' * (len(pairs) > 1)}", pairs))
    everything = [p for _, _, pairs in runs for p in pairs]
    if len(runs) > 1:
        lines.append(total(f"pooled, {len(runs)} pairs, {len(everything)} folds", everything))
    if any(p.same_machine is False for p in everything):
        lines.append("folds trained on other machines (torch, CPU kernels, threads, device or processes): their "
                     "difference holds the machines' rounding too, which alone changes a run (grasp_viz/train.py, "
                     "machine)")
    return "\n".join(lines)


@dataclass(frozen=True)
class VerifierLever:
    """A variant of the verifier's pick that ``measure_reranker`` pairs with the shipped one
    (``verify.verified``'s arguments): ``start``, a second net fitted on the same boxes from these
    weights (``verify.fit_crops``'s), the two nets' logits averaged; the ``pick`` best; plus
    ``weight`` times the re-ranker's logit."""

    start: dict | None = None
    pick: int = PICK
    weight: float = 0.0

    def describe(self) -> str:
        return (("the mean of the verifier and one started from the crops' fit, " if self.start is not None
                 else "the verifier, ") + f"among the {self.pick} best"
                + (f", plus {self.weight:g} x the re-ranker's logit" if self.weight else ""))


def measure_reranker(run, dataset, lever: VerifierLever | None = None) -> dict:
    """The re-ranker (``rerank.py``) and the verifier (``verify.py``) on a cross-validation
    ``run`` (``RUN/fold<F>/last.pt``, ``grasp-viz cv-rerank``): per fold, both fitted anew on
    the fold's own training images (the checkpoint's ``ids``) and scored on its validation and
    test images: the re-ranked top-1 against the plain one, and the verified top-1 (the
    verifier's pick among the re-ranked order's best) against the re-ranked one (what the
    checkpoint holds of either is left out); with ``lever``, also its top-1 against the verified.

    Returns:
        ``{"folds": [{"fold", "weights", "test": part, "validation": part}], "test": total,
        "validation": total}`` (and ``"lever"``, its description); a part lists ``images``,
        ``plain``, ``reranked`` and ``verified`` (correct counts), ``fixed`` and ``broken`` (ids:
        re-ranked against plain), ``verifier_fixed`` and ``verifier_broken`` (verified against
        re-ranked), and with ``lever`` ``lever`` (its count), ``lever_fixed`` and
        ``lever_broken`` (against verified); a total is ``reranker_total``'s.
    """
    run = Path(run)
    paths = {int(p.parent.name[4:]): p for p in run.glob("fold*/last.pt") if p.parent.name[4:].isdigit()}
    if not paths:
        raise ValueError(f"{run} holds no fold<F>/last.pt: give a grasp-viz cv output folder")
    data = open_cornell(dataset)
    folds = []
    for fold, path in sorted(paths.items()):
        detector = Detector.load(path, rerank=False)
        ids = detector.meta.get("ids")
        if not ids or not ids.get("train"):
            raise ValueError(f"{path} lists no training images (ids): the re-ranker has nothing to fit on")
        train_items = cornell_items(data, ids["train"])
        reranker, fitting = fit_on(detector, train_items), fitting_set(detector, train_items)
        # the same fitting boxes for the shipped verifier and the lever's second net: a paired draw
        nets = [fit(*fitting)] if fitting is not None else []
        if lever is not None and lever.start is not None and nets:
            nets.append(fit(*fitting, start=lever.start))
        predicted = {part: [(item, detector.predict(item.image)) for item in cornell_items(data, ids[part])]
                     for part in ("val", "test")}
        entry = {"fold": fold, "weights": reranker.to_json()}
        for part, name in (("val", "validation"), ("test", "test")):
            right = {}  # image id -> {order: whether its top-1 passes}
            for item, prediction in predicted[part]:
                firsts = top1s(prediction, item.image, reranker, nets, lever)
                passing = is_correct(prediction.grasps[list(firsts.values())], item.grasps)
                right[item.id] = dict(zip(firsts, passing.tolist()))

            entry[name] = part_counts(right, lever is not None)
        folds.append(entry)
    return {"run": str(run), "folds": folds, **({"lever": lever.describe()} if lever is not None else {}),
            **{name: reranker_total([f[name] for f in folds]) for name in ("test", "validation")}}


def part_counts(right: dict[str, dict[str, bool]], levered: bool = False) -> dict:
    """``measure_reranker``'s part from ``right``, image id -> {order (``top1s``'s): whether its
    top-1 passes}: the correct count of each order, and the ids each order fixed and broke against
    the one before it (re-ranked against plain, verified against re-ranked, lever against verified)."""
    orders = ("plain", "reranked", "verified") + ("lever",) * levered
    part = {"images": len(right), **{order: sum(r[order] for r in right.values()) for order in orders}}
    for new, old, prefix in (("reranked", "plain", ""), ("verified", "reranked", "verifier_"),
                             ("lever", "verified", "lever_"))[:len(orders) - 1]:
        part[f"{prefix}fixed"] = [i for i, r in right.items() if r[new] and not r[old]]
        part[f"{prefix}broken"] = [i for i, r in right.items() if r[old] and not r[new]]
    return part


def top1s(prediction, image: np.ndarray, reranker, nets: list, lever: VerifierLever | None = None) -> dict[str, int]:
    """The top-1 candidate (an index of ``prediction``, a ``detector.Prediction``) of each order
    ``measure_reranker`` pairs: ``plain`` (by score), ``reranked`` (``reranker``'s), ``verified``
    (``nets[0]``'s pick among its ``PICK`` best, as ``predict`` runs it) and, with ``lever``,
    ``lever`` (the mean of all of ``nets`` among its ``lever.pick`` best, plus ``lever.weight``
    times the re-ranker's logit). Without nets both verified orders are the re-ranked one."""
    order, logits = scored(prediction, image.shape[:2], reranker)
    firsts = {"plain": int(prediction.score_order()[0]), "reranked": int(order[0])}
    firsts["verified"] = int(verified(prediction, image, nets[:1], order)[0]) if nets else firsts["reranked"]
    if lever is not None:
        firsts["lever"] = int(verified(prediction, image, nets, order, lever.pick, logits, lever.weight)[0]) \
            if nets else firsts["reranked"]
    return firsts


def reranker_total(parts: list[dict]) -> dict:
    """Folds' parts (``measure_reranker``'s) together: the counts, the sign test ``p`` of all
    images fixed against all broken (``verifier_p``: the verifier's; ``lever_p``: the lever's,
    where the parts have one), and, per fold as cv's summary gives it, the mean and std of the
    plain, re-ranked, verified (and lever's) top-1 and of the changes (``change``: re-ranked minus
    plain; ``verifier_change``: verified minus re-ranked; ``lever_change``: lever minus verified)."""
    levered = all("lever" in p for p in parts)
    names = ("plain", "reranked", "verified") + ("lever",) * levered
    count = {key: sum(len(p[key]) for p in parts) for key in
             ("fixed", "broken", "verifier_fixed", "verifier_broken") + ("lever_fixed", "lever_broken") * levered}
    top1 = {key: np.array([p[key] / p["images"] for p in parts]) for key in names}
    changes = [("change", "reranked", "plain"), ("verifier_change", "verified", "reranked")] \
        + [("lever_change", "lever", "verified")] * levered
    return {"images": sum(p["images"] for p in parts), **{key: sum(p[key] for p in parts) for key in top1}, **count,
            "p": sign_test(count["fixed"], count["broken"]),
            "verifier_p": sign_test(count["verifier_fixed"], count["verifier_broken"]),
            **({"lever_p": sign_test(count["lever_fixed"], count["lever_broken"])} if levered else {}),
            **{f"{name}_top1": {"mean": float(v.mean()), "std": float(v.std())} for name, v in top1.items()},
            **{key: {"mean": float((top1[a] - top1[b]).mean()), "std": float((top1[a] - top1[b]).std())}
               for key, a, b in changes}}


def reranker_pooled(summaries: list[dict]) -> dict:
    """Several runs' ``measure_reranker`` summaries as one: every fold of every run in one
    ``reranker_total`` per part (e.g. a rule over two seeds' validation parts)."""
    folds = [f for s in summaries for f in s["folds"]]
    levers = {s.get("lever") for s in summaries}
    return {"run": f"pooled over {len(summaries)} runs", "folds": folds,
            **({"lever": levers.pop()} if len(levers) == 1 and None not in levers else {}),
            **{name: reranker_total([f[name] for f in folds]) for name in ("test", "validation")}}


def reranker_report(summary: dict, per_fold: bool = True) -> str:
    """The lines ``grasp-viz cv-rerank`` prints (``measure_reranker``'s or ``reranker_pooled``'s
    summary): per fold, then the totals."""
    def counts(part: dict, fixed: int, broken: int) -> str:
        return (f"{part['plain']} -> {part['reranked']} -> {part['verified']} of {part['images']} "
                f"({fixed} fixed, {broken} broken)")

    lines = [f"fold {f['fold']}: " + "; ".join(
        f"{name} {counts(f[name], len(f[name]['fixed']), len(f[name]['broken']))}" for name in ("test", "validation"))
        for f in summary["folds"]] if per_fold else []
    lines.append("plain -> re-ranked -> verified; fixed and broken: re-ranked against plain")
    for name in ("test", "validation"):
        t = summary[name]
        lines.append(f"{name}, {len(summary['folds'])} folds: top-1 {100 * t['plain_top1']['mean']:.1f} -> "
                     f"{100 * t['reranked_top1']['mean']:.1f} ± {100 * t['reranked_top1']['std']:.1f} %, change "
                     f"{100 * t['change']['mean']:+.1f} ± {100 * t['change']['std']:.1f} points; "
                     f"{counts(t, t['fixed'], t['broken'])}, sign test p = {t['p']:.2f}")
        lines.append(f"{name}, the verifier: top-1 {100 * t['verified_top1']['mean']:.1f} ± "
                     f"{100 * t['verified_top1']['std']:.1f} %, change {100 * t['verifier_change']['mean']:+.1f} ± "
                     f"{100 * t['verifier_change']['std']:.1f} points against the re-ranked; "
                     f"{t['verifier_fixed']} fixed, {t['verifier_broken']} broken, sign test p = {t['verifier_p']:.2f}")
        if "lever" in t:
            lines.append(f"{name}, the lever ({summary.get('lever', 'mixed levers')}): {t['lever']} of {t['images']}, "
                         f"top-1 {100 * t['lever_top1']['mean']:.1f} ± {100 * t['lever_top1']['std']:.1f} %, change "
                         f"{100 * t['lever_change']['mean']:+.1f} ± {100 * t['lever_change']['std']:.1f} points "
                         f"against the verified; {t['lever_fixed']} fixed, {t['lever_broken']} broken, "
                         f"sign test p = {t['lever_p']:.2f}")
    return "\n".join(lines)
