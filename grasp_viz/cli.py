"""The `grasp-viz` command line: one subcommand per task; the work lives in the modules."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import fields
from pathlib import Path

from grasp_viz import __version__
from grasp_viz.cornell import CornellFormatError, open_cornell
from grasp_viz.paths import DEMO_ROOT

def cmd_data(args: argparse.Namespace) -> None:
    dataset = open_cornell(args.path, strict=not args.lenient, decode_images=True)
    print(dataset.summary.report())
    if args.splits is not None:
        from grasp_viz.splits import find_object_map, image_folds, object_folds, read_object_map, write_split

        args.splits.mkdir(parents=True, exist_ok=True)
        name = args.name or Path(args.path).resolve().name
        made = {"image": image_folds(dataset.ids, args.folds, args.seed)}
        try:
            made["object"] = object_folds(dataset.ids, read_object_map(find_object_map(args.path)), args.folds, args.seed)
        except FileNotFoundError as error:
            print(f"  no object-wise split: {error}")
        for kind, folds in made.items():
            path = args.splits / f"{name}-{kind}-{args.folds}fold-seed{args.seed}.txt"
            write_split(path, folds, f"{kind} folds, k={args.folds}, seed={args.seed}, from grasp-viz data --splits")
            print(f"  wrote {path}")


def train_config(args: argparse.Namespace):
    from grasp_viz.train import TrainConfig

    names = {f.name for f in fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in vars(args).items() if k in names and v is not None})
    if args.no_pretrained:
        cfg.pretrained = None
    if cfg.pretrained is None and cfg.init is None and getattr(args, "init_folds", None) is None:  # cv's own --init
        print("grasp-viz: no ImageNet weights (--pretrained or GRASP_VIZ_WEIGHTS): "
              "training from scratch", file=sys.stderr)
    return cfg


def cmd_train(args: argparse.Namespace) -> None:
    from grasp_viz.train import train

    path = train(train_config(args))
    if int(os.environ.get("RANK", 0)) == 0:  # under torchrun, one line, from the process that wrote it
        print(f"checkpoint: {path}")


def cmd_cv(args: argparse.Namespace) -> None:
    from grasp_viz.crossval import cross_validate, report

    cfg = train_config(args)
    if args.out is None:
        cfg.out = Path(f"runs/cv-{cfg.split}")
    print(report(cross_validate(cfg, args.only, args.init_folds)))


def cmd_cv_rerank(args: argparse.Namespace) -> None:
    from grasp_viz.cornell import atomic_write_text
    from grasp_viz.crossval import VerifierLever, measure_reranker, reranker_pooled, reranker_report

    lever = None
    if args.verifier_crops is not None or args.pick is not None or args.rerank_weight:
        from grasp_viz.verify import PICK

        start = None
        if args.verifier_crops is not None:
            from grasp_viz.crops import crop_items, open_crops
            from grasp_viz.verify import fit_crops

            crops = open_crops(args.verifier_crops)
            net = fit_crops(crop_items(crops))
            if net is None:
                raise ValueError(f"{args.verifier_crops}: no crop has a label: nothing to fit the crops' start on")
            start = net.state_dict()
        lever = VerifierLever(start, args.pick or PICK, args.rerank_weight)
    summaries = []
    for folder in args.folders:
        summaries.append(measure_reranker(folder, args.dataset, lever))
        atomic_write_text(folder / "rerank.json", json.dumps(summaries[-1], indent=1) + "\n")
    if len(summaries) == 1:
        print(json.dumps(summaries[0], indent=1) if args.json else reranker_report(summaries[0]))
        return
    pooled = reranker_pooled(summaries)
    print(json.dumps({"runs": summaries, "pooled": pooled}, indent=1) if args.json else "\n\n".join(
        [f"{s['run']}:\n{reranker_report(s)}" for s in summaries]
        + [f"{pooled['run']}:\n{reranker_report(pooled, per_fold=False)}"]))


def cmd_cv_compare(args: argparse.Namespace) -> None:
    from dataclasses import asdict

    from grasp_viz.crossval import pair_folds, pairs_report, pooled, read_summary

    if len(args.runs) % 2:
        raise ValueError(f"give runs in pairs, A B [A B ...]: {len(args.runs)} given")
    runs = []
    for name_a, name_b in zip(args.runs[::2], args.runs[1::2]):
        runs.append((name_a, name_b, pair_folds(read_summary(name_a), read_summary(name_b), args.checkpoint,
                                                (name_a, name_b), args.part)))
    if args.json:
        print(json.dumps({"checkpoint": args.checkpoint, "part": args.part, "pairs": [
            {"a": a, "b": b, "folds": [asdict(p) for p in pairs], "total": pooled(pairs)} for a, b, pairs in runs],
            "pooled": pooled([p for _, _, pairs in runs for p in pairs])}, indent=1))
    else:
        print(pairs_report(runs, args.checkpoint, args.part))


def cmd_tune(args: argparse.Namespace) -> None:
    from grasp_viz.tune import report, tune

    cfg = train_config(args)
    if args.out is None:
        cfg.out = Path("runs/tune")
    print(report(tune(cfg, args.only)))


def evaluation(args: argparse.Namespace, dataset, items, checkpoint: Path | None, predictions: Path | None):
    """One model scored for ``eval``: a checkpoint, or another detector's predictions file
    (then no network runs); its warnings go to stderr."""
    from grasp_viz.data import trained_count
    from grasp_viz.detector import Detector
    from grasp_viz.evaluate import evaluate_items, evaluate_predictions
    from grasp_viz.predictions import coverage, load_predictions, matched

    if predictions is not None:
        loaded = load_predictions(predictions)
        names = [dataset[item.id].image_path.name for item in items]
        print(f"grasp-viz eval: {coverage(*matched(loaded, names, predictions), len(names))}", file=sys.stderr)
        return evaluate_predictions(items, loaded, names)
    detector = Detector.load(checkpoint, args.device, args.tta, args.rerank)
    if notice := detector.order_notice(args.full_image):
        print(f"grasp-viz eval: {notice}", file=sys.stderr)
    if "trained_on" not in detector.meta:
        print("grasp-viz eval: warning: this checkpoint does not record its training images: "
              f"it may have been trained on some of these ({detector.meta['path']})", file=sys.stderr)
    else:
        seen = trained_count(detector.meta["trained_on"], [item.image for item in items])
        if seen:
            print(f"grasp-viz eval: warning: {seen} of these {len(items)} images were in the checkpoint's "
                  f"training set ({detector.meta['path']})", file=sys.stderr)
    return evaluate_items(detector, items, full_image=args.full_image)


def cmd_eval(args: argparse.Namespace) -> None:
    import numpy as np

    from grasp_viz.compare import Comparison, is_predictions_file
    from grasp_viz.data import cornell_items
    from grasp_viz.labels import LabelStore
    from grasp_viz.train import TrainConfig, split_ids

    dataset = open_cornell(args.dataset)
    ids = dataset.ids
    if args.fold is not None:
        cfg = TrainConfig(dataset=args.dataset, split=args.split, fold=args.fold, folds=args.folds,
                          objects=args.objects, seed=args.seed, val_fraction=0)
        ids = split_ids(cfg, ids)[2]
    store = LabelStore.existing(args.labels, dataset) if args.labels is not None else None
    items = cornell_items(dataset, ids, store)
    if store is not None:
        changed = sum(not np.array_equal(item.grasps, dataset[item.id].pos) for item in items)
        print(f"grasp-viz eval: scored against the corrected labels in {args.labels} "
              f"({changed} of {len(items)} images changed)", file=sys.stderr)
    result = evaluation(args, dataset, items, args.checkpoint, args.predictions)
    if args.compare is None:
        print(json.dumps(result.to_json(), indent=1) if args.json else result.report())
        return
    other = evaluation(args, dataset, items, *((None, args.compare) if is_predictions_file(args.compare)
                                               else (args.compare, None)))
    comparison = Comparison(result.ids, result.overlaps, other.overlaps)
    name_a, name_b = str(args.predictions or args.checkpoint or "the shipped model"), str(args.compare)
    print(json.dumps(comparison.to_json(name_a, name_b), indent=1) if args.json else comparison.report(name_a, name_b))


def cmd_predict(args: argparse.Namespace) -> None:
    from grasp_viz.cornell import list_images, load_image
    from grasp_viz.detector import Detector
    from grasp_viz.geometry import grasps_to_corners

    detector = Detector.load(args.checkpoint, args.device, args.tta, args.rerank)
    images = []
    for path in [image for path in args.paths for image in list_images(path)]:
        prediction = detector.predict(load_image(path), full_image=args.full_image)
        # The paper discards candidates with a corner outside the network input; keep them
        # only when nothing is inside, so the first grasp is always the top-1.
        order = prediction.order()
        if prediction.inside.any():
            order = order[prediction.inside[order]]
        if args.top > 0:
            order = order[:args.top]
        grasps = prediction.grasps[order]
        images.append({"image": path.name, "path": str(path), "grasps": [
            {"x": g[0], "y": g[1], "w": g[2], "h": g[3], "theta": g[4], "score": float(s), "corners": c.tolist()}
            for g, s, c in zip(grasps.tolist(), prediction.scores[order], grasps_to_corners(grasps))
        ]})
    try:  # allow_nan=False: a NaN or inf would be written as invalid JSON
        text = json.dumps({"images": images}, indent=1, allow_nan=False)
    except ValueError as error:
        raise ValueError(f"{detector.meta['path']}: its predictions are not finite (NaN/inf); "
                         "no JSON written") from error
    if args.output:
        Path(args.output).write_text(text + "\n")
    else:
        print(text)


def cmd_serve(args: argparse.Namespace) -> None:
    from grasp_viz.app import serve

    serve(args.dataset, args.checkpoint, args.host, args.port, args.full_image, args.labels, args.predictions,
          device=args.device, tta=args.tta, compare=args.compare, cache=args.cache, rerank=args.rerank)


def cmd_bench(args: argparse.Namespace) -> None:
    from grasp_viz.bench import main as bench

    if args.browser:
        from grasp_viz.browser_bench import main as browser_bench

        browser_bench(args.dataset, args.checkpoint, args.repeats)
    else:
        bench(args.dataset, args.checkpoint, args.repeats, args.threads, args.retrain, args.scale, args.score_limit)


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    if not text.strip().lstrip("+").isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return int(text)


def finite_float(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def device_option(p) -> None:
    p.add_argument("--device", default="auto", help="auto (CUDA when there is a GPU, else the CPU), cpu or cuda[:N]")


def tta_option(p) -> None:
    p.add_argument("--tta", action="store_true", help="test-time augmentation: rank the candidates by the vote "
                   "of the input turned and mirrored (8 views in one batch; not in the paper)")


def rerank_option(p) -> None:
    p.add_argument("--no-rerank", dest="rerank", action="store_false",
                   help="the paper's order, by score, even where the checkpoint has a re-ranker and verifier "
                   "(grasp_viz/rerank.py, grasp_viz/verify.py)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="grasp-viz", description=__doc__)
    parser.add_argument("--version", action="version", version=f"grasp-viz {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("data", help="summarise a Cornell root: images, rectangles, problems")
    p.add_argument("path", nargs="?", type=Path, default=DEMO_ROOT,
                   help="Cornell root: folders 01..10 or one flat folder (default: the demo set)")
    p.add_argument("--lenient", action="store_true",
                   help="skip malformed samples with a warning instead of stopping at the first")
    p.add_argument("--splits", type=Path, metavar="DIR", help="also write image- and object-wise split files here")
    p.add_argument("--name", help="prefix of the split files (default: the root's folder name)")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_data)

    def split_options(p):
        p.add_argument("--dataset", type=Path, default=DEMO_ROOT, help="Cornell root (default: the demo set)")
        p.add_argument("--split", choices=["image", "object"], default="image", help="how folds are made")
        p.add_argument("--fold", type=int, help="test fold, 0-based (left out of training / the one scored)")
        p.add_argument("--folds", type=int, default=5, help="number of folds")
        p.add_argument("--objects", type=Path, help="object map in z.txt format (default: found in the root)")
        p.add_argument("--seed", type=int, default=0, help="seed of the folds (and of training)")

    def train_options(p):
        split_options(p)
        p.add_argument("--backbone", choices=["mobilenet_v2", "resnet18", "resnet34", "resnet50", "resnet101"])
        p.add_argument("--pretrained", type=Path, help="torchvision ImageNet weights (default: $GRASP_VIZ_WEIGHTS)")
        p.add_argument("--no-pretrained", action="store_true", help="train from random weights")
        p.add_argument("--crops", type=Path, help="augmented Cornell crops folder, added to the training side")
        p.add_argument("--extra", type=Path, nargs="+", help="more Cornell roots added whole to the training side")
        p.add_argument("--labels", type=Path, help="labels directory: train on the corrected positives")
        p.add_argument("--init", type=Path, help="fine-tune from this checkpoint's weights")
        p.add_argument("--log", "--log-file", type=Path, dest="log",
                       help="append one JSON line per iteration here (under torchrun: --log-file)")
        p.add_argument("--iterations", type=int)
        p.add_argument("--batch-size", type=int)
        p.add_argument("--optimizer", choices=["adamw", "sgd"], help="default adamw (see grasp_viz/train.py)")
        p.add_argument("--lr", type=float)
        p.add_argument("--schedule", choices=["cosine", "inverse"], help="learning rate: cosine to 0 (default) "
                       "or the paper-era lr / (1 + gamma * step)")
        p.add_argument("--momentum", type=float)
        p.add_argument("--weight-decay", type=float)
        p.add_argument("--val-fraction", type=float, help="share of the training images held out for validation")
        p.add_argument("--subsample", type=int, metavar="K", help="train on 1/K of the training images of --dataset "
                       "(a learning curve; the crops, --extra, validation and test unchanged)")
        p.add_argument("--eval-every", type=int, help="iterations between validations")
        p.add_argument("--anchor-size", type=float)
        p.add_argument("--k", type=int, help="anchor angles per cell")
        p.add_argument("--output-stride", type=int, choices=(32, 16), help="input pixels per feature-map cell: 32 "
                       "(the paper's 10 x 10 map at 320 px) or 16 (the last stage dilated; not the paper's)")
        p.add_argument("--full-share", type=float, metavar="SHARE",
                       help="share of each batch taken from the full images rather than the --crops (default: by count)")
        p.add_argument("--border-positives", type=float, metavar="DEG",
                       help="a GT this close to its angle bin's border is also positive for the next bin (not the paper's)")
        p.add_argument("--cell-positives", type=float, metavar="PX",
                       help="a GT centre this close to its cell's border is also positive for the cell across it (not the paper's)")
        p.add_argument("--ignore-correct", action="store_true", default=None,
                       help="mine no hard negative whose decoded box passes the metric (not the paper's)")
        p.add_argument("--freeze-bn", action="store_true", default=None,
                       help="keep the batch norms' statistics and scales from the start, ImageNet's (not the paper's)")
        p.add_argument("--rank-loss", type=float, metavar="WEIGHT",
                       help="add a listwise ranking term: a softmax over each image's anchors, its positives the "
                       "target (not the paper's; 0: off)")
        p.add_argument("--quality-target", action="store_true", default=None,
                       help="a positive's class target is its decoded box's Jaccard with its GT, not 1 (not the paper's)")
        p.add_argument("--reg-weight", type=float, metavar="ALPHA", help="weight of the regression term (paper: 10)")
        p.add_argument("--target-std", type=float, nargs=5, metavar="S",
                       help="divide the offsets' residuals by these in the smooth-L1 (tx ty tw th t_theta; the "
                       "co-author's code: 0.1 0.1 0.2 0.2 0.1 with --reg-weight 2; the paper: none)")
        p.add_argument("--nearby-radius", type=float, metavar="PX",
                       help="a positive regresses onto the nearest of the GTs of its angle bin within PX of its "
                       "centre, not only onto its matched GT (not the paper's; 0: off)")
        p.add_argument("--anchor-offset", type=float, metavar="DEG",
                       help="turn the anchor angles (90/k puts 0 and 90 deg at bin centres; the paper: 0)")
        p.add_argument("--max-shift", type=float, help="augmentation: crop shift in px (paper: 50)")
        p.add_argument("--max-angle", type=float, help="augmentation: rotation in degrees (paper: 15)")
        p.add_argument("--train-seed", type=int, help="seed of training only (default: --seed): reruns on one split")
        p.add_argument("--threads", type=int)
        p.add_argument("--ema", type=float, metavar="DECAY",
                       help="also keep an exponential moving average of the weights (e.g. 0.998), saved as ema.pt")
        device_option(p)
        p.add_argument("--out", type=Path, help="output folder (default: runs/latest)")
        p.add_argument("--resume", type=Path, help="continue from a last.pt: its weights, optimiser, step and data stream")
        p.add_argument("--no-rerank", dest="rerank", action="store_false", default=None,
                       help="fit no re-ranker and verifier at the end (grasp_viz/rerank.py, grasp_viz/verify.py): "
                       "the checkpoints keep the paper's order")
        p.add_argument("--no-progress", dest="progress", action="store_false",
                       help="no progress bar: stderr then carries only warnings and errors (for logs, child processes)")

    p = sub.add_parser("train", help="train FCGN on a Cornell-format dataset (CPU)")
    train_options(p)
    p.set_defaults(run=cmd_train)

    p = sub.add_parser("cv", help="k-fold cross-validation: train on k-1 folds, score the held-out one")
    train_options(p)
    p.add_argument("--only", type=int, nargs="+", help="run only these folds")
    p.add_argument("--init-folds", type=Path, metavar="RUN",
                   help="fine-tune each fold from RUN/fold<F>/last.pt, an earlier cv on the same folds "
                        "(e.g. on the full images alone after a run with --crops)")
    p.set_defaults(run=cmd_cv)

    p = sub.add_parser("cv-compare", help="pair cross-validations on the same folds image by image: B - A, "
                       "images fixed and broken, sign test")
    p.add_argument("runs", nargs="+", metavar="RUN", help="cv output folders (or their summary.json) in pairs: "
                   "A B [A B ...], e.g. baseline and lever for each training seed; the pairs are also pooled")
    p.add_argument("--checkpoint", choices=("last", "kept", "plain", "ema"), default="last",
                   help="which scoring to pair: the last step (default), the one kept by validation, the last step "
                   "in the paper's order (without its re-ranker), the EMA")
    p.add_argument("--part", choices=("test", "validation"), default="test",
                   help="which images: the test folds (default), or the folds' validation parts, where a rule "
                   "written before the runs may choose between them (the test folds never should)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_cv_compare)

    p = sub.add_parser("cv-rerank", help="a learned re-ranker of each image's 10 best candidates and a verifier "
                       "of the 3 best, fitted per fold on its training images, against the plain top-1 (writes "
                       "RUN/rerank.json; several runs are also pooled)")
    p.add_argument("folders", type=Path, nargs="+", metavar="RUN",
                   help="grasp-viz cv output folders (RUN/fold<F>/last.pt)")
    p.add_argument("--dataset", required=True, help="the Cornell root the run was made on")
    p.add_argument("--verifier-crops", type=Path, metavar="CROPS",
                   help="a lever: a second verifier per fold, started from a fit on these augmented crops' labels, "
                   "the two nets' logits averaged (paired against the shipped verifier; model card)")
    p.add_argument("--pick", type=positive_int, metavar="K", help="a lever: the verifier picks among the K best")
    p.add_argument("--rerank-weight", type=finite_float, default=0.0, metavar="B",
                   help="a lever: B times the re-ranker's logit added to the verifier's")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_cv_rerank)

    p = sub.add_parser("tune", help="hyper-parameter attempts scored on validation parts, never a test fold")
    train_options(p)
    p.add_argument("--only", nargs="+", metavar="ATTEMPT", help="run only these attempts (and the baseline)")
    p.set_defaults(run=cmd_tune)

    p = sub.add_parser("eval", help="score a checkpoint with the rectangle metric (Tables I and II)")
    split_options(p)
    p.add_argument("--checkpoint", type=Path, help="default: the shipped model in model/")
    p.add_argument("--predictions", type=Path, metavar="FILE",
                   help="score another detector's predictions (the JSON that predict writes) instead of a model")
    p.add_argument("--compare", type=Path, metavar="CHECKPOINT_OR_PREDICTIONS",
                   help="also score model B, a checkpoint or a predictions .json, and compare them image by image "
                   "(fixed / broken by B, Tables I and II of both, sign test)")
    p.add_argument("--full-image", action="store_true", help="run on the whole image, not the centre 320 crop")
    p.add_argument("--labels", type=Path, help="score against the positives corrected in the tool (the labels "
                   "directory serve writes), not the dataset's")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    device_option(p)
    tta_option(p)
    rerank_option(p)
    p.set_defaults(run=cmd_eval)

    p = sub.add_parser("predict", help="predict grasps on images or folders, as JSON")
    p.add_argument("paths", nargs="+", type=Path, help="images, folders of images, or a Cornell root")
    p.add_argument("--checkpoint", type=Path, help="default: the shipped model in model/")
    p.add_argument("--output", type=Path, help="write the JSON here instead of stdout")
    p.add_argument("--full-image", action="store_true", help="run on the whole image, not the centre 320 crop")
    p.add_argument("--top", type=int, default=10, help="grasps per image, best first (0: all)")
    device_option(p)
    tta_option(p)
    rerank_option(p)
    p.set_defaults(run=cmd_predict)

    p = sub.add_parser("serve", help="the browser tool (viser): browse images, labels, anchors, predictions")
    p.add_argument("--dataset", type=Path, default=DEMO_ROOT,
                   help="Cornell root, folder of images, or one image (default: the demo set)")
    p.add_argument("--checkpoint", type=Path, help="default: the shipped model in model/")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="viser moves to the next free port if busy")
    p.add_argument("--full-image", action="store_true", help="run on the whole image, not the centre 320 crop")
    p.add_argument("--labels", type=Path, help="where label corrections are saved "
                   "(default: $XDG_DATA_HOME/grasp-viz/labels/<dataset>-<hash>, never the dataset)")
    p.add_argument("--predictions", type=Path, metavar="FILE",
                   help="show another detector's predictions (the JSON that predict writes) instead of the model's")
    p.add_argument("--compare", type=Path, metavar="CHECKPOINT_OR_PREDICTIONS",
                   help="a second model (a checkpoint, or a .json of predictions) shown beside it: both top-1s, "
                        "the filters fixed / broken by B and both wrong, paired Tables I and II")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="prediction cache: reopening a dataset runs no network (default: $XDG_CACHE_HOME/grasp-viz/predictions)")
    device_option(p)
    tta_option(p)
    rerank_option(p)
    p.set_defaults(run=cmd_serve)

    p = sub.add_parser("bench", help="speed figures: medians and ratios measured side by side")
    p.add_argument("--dataset", type=Path, default=DEMO_ROOT, help="Cornell root (default: the demo set)")
    p.add_argument("--checkpoint", type=Path, help="default: the shipped model in model/")
    p.add_argument("--repeats", type=int, default=20,
                   help="timed runs per measurement (figure 1, predict vs backbone: five times as many)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--retrain", action="store_true", help="also time a fine-tuning epoch and the default retrain")
    p.add_argument("--browser", action="store_true",
                   help="instead: the tool in headless Chromium, gesture -> changed pixels (slider, next image)")
    p.add_argument("--scale", type=int, nargs="+", metavar="N",
                   help="instead: the tool on generated sets of N images (open, first image, scoring, memory, reopen)")
    p.add_argument("--score-limit", type=int, default=200, metavar="M",
                   help="with --scale: images scored (and read back on the reopen) per set")
    p.set_defaults(run=cmd_bench)
    return parser


def describe(error: OSError) -> str:
    """``"<path>: <why>"`` when the error names its file (as ``open`` does), else its text."""
    return f"{error.filename}: {error.strerror}" if error.filename and error.strerror else str(error)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except (CornellFormatError, ValueError) as error:
        print(f"grasp-viz {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a file that cannot be read or written: not found, denied, a folder, disk full
        print(f"grasp-viz {args.command}: error: {describe(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
