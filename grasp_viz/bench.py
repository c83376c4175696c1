"""`grasp-viz bench`: speed figures measured side by side in one run, as medians and ratios.

Each pair is timed interleaved (A, B, A, B, ...) so that machine noise hits both alike:

1. end-to-end ``Detector.predict`` (crop, network, decode, map back) vs the backbone it runs
   (``FIGURE_1_PAIRS`` times the pairs);
   1a. that backbone (batch norm folded) vs the trained one; 1b. predict in channels-last vs
   contiguous memory; 1c. with test-time augmentation vs without; 1d. the two sibling heads
   as predict runs them (one matrix product, ``network.conv3x3_matrix``) vs two convolutions;
   1e. with the checkpoint's re-ranker and verifier (``rerank.py``, ``verify.py``) vs without, where it has them;
2. the paper's matching vs IoU matching (rotated Jaccard >= 0.5, ``geometry.jaccard``) on the GTs of
   the dataset's centre crops;
3. scoring a whole dataset with the rectangle metric (Tables I and II) vs one image;
4. training images/s (augmentation, targets, loss, backward, SGD step) vs forward + backward
   of the network alone on a fixed batch;
5. the browser tool's slider change and image switch (server side), every prediction drawn;
6. with ``--retrain``: a fine-tuning epoch and the tool's default retrain, as child processes.

``--scale N [N ...]`` instead measures the tool at dataset scale (``scale_timings``) on
generated Cornell-format sets of N images: open time, first image, scoring throughput,
resident memory, and the reopen with every prediction read back from the disk cache.
"""

from __future__ import annotations

import copy
import os
import shutil
import statistics
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.augment import OUT_SIZE, center_crop
from grasp_viz.cornell import open_cornell
from grasp_viz.data import GraspDataset, cornell_items, collate, to_tensor
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector
from grasp_viz.loss import fcgn_loss, targets
from grasp_viz.matching import match, match_iou
from grasp_viz.metric import paper_tables, top1_overlaps
from grasp_viz.network import FCGN


# Figure 1 is issue 12's target (at most 1.15): a ratio of two medians of ~20 ms on a shared
# machine whose timings swing from call to call, so it gets this many times the pairs of the others.
FIGURE_1_PAIRS = 5


def interleaved(a, b, repeats: int) -> tuple[float, float]:
    """Median seconds of ``a()`` and of ``b()``, timed alternately after one warm-up each."""
    a(), b()
    times_a, times_b = [], []
    for _ in range(repeats):
        for f, times in ((a, times_a), (b, times_b)):
            tic = time.perf_counter()
            f()
            times.append(time.perf_counter() - tic)
    return statistics.median(times_a), statistics.median(times_b)


def line(name: str, a: str, ta: float, b: str, tb: float, unit=1e3, suffix="ms") -> str:
    return (f"{name:<34} {a}: {ta * unit:9.2f} {suffix}   {b}: {tb * unit:9.2f} {suffix}"
            f"   ratio {ta / tb:6.2f}")


def run(dataset, detector: Detector, repeats: int = 20, batch_size: int = 8, threads: int = 2) -> list[str]:
    torch.set_num_threads(threads)
    items = cornell_items(dataset, dataset.ids)
    rows = []

    # 1. predict end to end vs the backbone it runs, on the same image (its centre crop: the
    # pixels for the inference copy, which normalises in its first convolution, the normalised
    # input for the trained backbone), both in the memory layout predict uses
    image = items[0].image
    crop = center_crop(image, items[0].grasps, items[0].scale, OUT_SIZE)[0]
    pixels = torch.from_numpy(crop[None]).movedim(-1, -3)
    x = ((to_tensor(crop)[None] - detector.model.mean) / detector.model.std).contiguous(memory_format=torch.channels_last)
    pairs = FIGURE_1_PAIRS * repeats
    with torch.inference_mode():
        ta, tb = interleaved(lambda: detector.predict(image), lambda: detector.net.backbone(pixels), pairs)
    rows.append(line("1. predict vs backbone (1 image)", "predict", ta, "backbone", tb) + f"   ({pairs} pairs)")
    # 1a. the backbone predict runs (batch norms and normalisation folded, network.fused) vs the
    # trained one on the normalised input
    with torch.inference_mode():
        ta, tb = interleaved(lambda: detector.net.backbone(pixels), lambda: detector.model.backbone(x), repeats)
    rows.append(line("1a. backbone: folded vs not", "folded", ta, "as trained", tb))
    # 1b. the same predict with the weights in the default (contiguous) layout
    plain = Detector(copy.deepcopy(detector.model).to(memory_format=torch.contiguous_format), detector.anchors, {})
    ta, tb = interleaved(lambda: detector.predict(image), lambda: plain.predict(image), repeats)
    rows.append(line("1b. predict: channels-last vs not", "channels-last", ta, "contiguous", tb)
                + f"   ({1 / ta:.1f} vs {1 / tb:.1f} images/s)")
    # 1c. test-time augmentation (8 views and their vote) vs the plain predict
    voted = Detector(detector.model, detector.anchors, {}, tta=True)
    ta, tb = interleaved(lambda: voted.predict(image), lambda: detector.predict(image), max(3, repeats // 4))
    rows.append(line("1c. predict: --tta vs plain", "tta", ta, "plain", tb))

    # 1d. the heads as predict runs them (FCGN.heads of the inference copy: one matrix product) vs two
    net = detector.net
    with torch.inference_mode():
        features = net.backbone(pixels)
        ta, tb = interleaved(lambda: net.heads(features), lambda: (net.reg_head(features), net.cls_head(features)), repeats)
    rows.append(line("1d. heads: product vs two convs", "product", ta, "two convs", tb))

    # 1e. the checkpoint's re-ranker and verifier (rerank.py, verify.py) vs the paper's order:
    # what they add to predict
    if detector.ranked_input():
        unranked = replace(detector, reranker=None, verifier=None)
        ta, tb = interleaved(lambda: detector.predict(image), lambda: unranked.predict(image), repeats)
        rows.append(line("1e. predict: re-ranked vs not", "re-ranked", ta, "by score", tb))

    # 2. matching on the GTs of every centre crop
    crops = [torch.from_numpy(center_crop(i.image, i.grasps)[1]).float() for i in items]
    anchors = detector.anchors.anchors((10, 10))
    ta, tb = interleaved(lambda: [match(g, (10, 10), detector.anchors) for g in crops],
                         lambda: [match_iou(g, anchors) for g in crops], max(3, repeats // 4))
    rows.append(line(f"2. matching, {len(crops)} crops", "paper", ta, "IoU>=0.5", tb))
    positives = sum(int((match(g, (10, 10), detector.anchors) >= 0).sum()) for g in crops)
    positives_iou = sum(int((match_iou(g, anchors) >= 0).sum()) for g in crops)
    rows.append(f"{'':<34} positives: paper {positives}, IoU {positives_iou}, GTs {sum(len(g) for g in crops)}")

    # 3. the rectangle metric over the whole dataset (top-1 = a GT moved by 5 px)
    rng = np.random.default_rng(0)
    top1 = [i.grasps[0] + [*rng.normal(0, 5, 2), 0, 0, 0] for i in items]
    gts = [i.grasps for i in items]
    ta, tb = interleaved(lambda: paper_tables(top1_overlaps(top1, gts)),
                         lambda: paper_tables(top1_overlaps(top1[:1], gts[:1])), max(3, repeats // 4))
    rows.append(line(f"3. metric, {len(items)} images vs 1", "all", ta, "one", tb))

    # 4. training throughput vs forward + backward alone
    model = FCGN(detector.model.backbone_name, k=detector.anchors.k, output_stride=detector.model.stride)
    model = model.to(memory_format=torch.channels_last)
    model.train()
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    data = GraspDataset(items, train=True)
    fixed = collate([data[i % len(data)] for i in range(batch_size)])

    def train_step():
        images, g = collate([data[i] for i in rng.integers(0, len(data), batch_size)])
        outputs = model(images.contiguous(memory_format=torch.channels_last))
        loss = fcgn_loss(outputs, *targets(g, outputs["grid"], detector.anchors))["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def forward_backward():
        outputs = model(fixed[0].contiguous(memory_format=torch.channels_last))
        (outputs["deltas"].sum() + outputs["logits"].sum()).backward()

    ta, tb = interleaved(train_step, forward_backward, max(3, repeats // 4))
    rows.append(f"{f'4. training, batch {batch_size}':<34} train step: {batch_size / ta:6.1f} img/s"
                f"   forward+backward: {batch_size / tb:6.1f} img/s   ratio {tb / ta:6.2f}")
    return rows


def app_timings(dataset_root: Path, detector: Detector, repeats: int) -> list[str]:
    """Server-side time of the browser tool's two hot paths, with every prediction drawn:
    a slider change (re-filter + redraw, inference cached) and a switch to an image not yet
    seen (inference included). The tab draws into the server's scene, so no browser is needed."""
    from types import SimpleNamespace

    import viser

    from grasp_viz.app import App, Tab
    from grasp_viz.session import Session, open_entries

    rows = []
    for full_image in (False, True):
        session = Session(open_entries(dataset_root), detector, full_image=full_image)
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        app = App(server, session)
        client = SimpleNamespace(scene=server.scene, gui=server.gui, atomic=server.atomic,
                                 camera=SimpleNamespace(), client_id=0)
        tab = Tab(client)
        app.tabs[0] = tab
        app.build_panel(tab)
        tab.view.score_threshold, tab.view.top_k = 0.0, 2000  # every prediction
        app.render(tab)
        drawn = len(tab.drawn["pred"][1])
        slider = []
        for i in range(repeats):
            tab.view.score_threshold = 0.001 * (i % 2)  # a slider move; the same 1800 drawn
            tic = time.perf_counter()
            app.render(tab)
            slider.append(time.perf_counter() - tic)
        switch = []
        for i in range(1, min(repeats, len(session.entries) - 1) + 1):
            tab.view.index = i  # a first visit: inference included
            tic = time.perf_counter()
            app.render(tab)
            switch.append(time.perf_counter() - tic)
        app.stop()
        server.stop()
        mode = "full image" if full_image else "centre crop"
        rows.append(f"5. app ({mode}), {drawn} predictions drawn: slider change {1e3 * statistics.median(slider):7.1f} ms"
                    f"   switch image (first visit) {1e3 * statistics.median(switch):7.1f} ms")
    return rows


def retrain_timings(dataset_root: Path, checkpoint: Path) -> list[str]:
    """Wall time of a fine-tuning epoch over the dataset and of the tool's default retrain,
    each a real child process as the tool runs it (start-up and data loading included)."""
    import math
    import tempfile

    from grasp_viz.labels import LabelStore
    from grasp_viz.retrain import ITERATIONS, Retrainer

    dataset = open_cornell(dataset_root)
    epoch = math.ceil(0.9 * len(dataset) / 8)  # the training side after the 10 % validation part
    rows = []
    with tempfile.TemporaryDirectory() as labels:
        for name, iterations in ((f"one epoch ({epoch} iterations)", epoch), (f"default retrain ({ITERATIONS})", ITERATIONS)):
            retrainer = Retrainer(dataset_root, LabelStore(labels, dataset), iterations=iterations)
            tic = time.perf_counter()
            retrainer.start(checkpoint)
            while retrainer.poll().state == "running":
                time.sleep(0.2)
            rows.append(f"6. fine-tune {name} on {len(dataset)} images: {time.perf_counter() - tic:6.1f} s "
                        f"({retrainer.status.state})")
    return rows


SCENES = 30  # distinct scenes of a scale set: the demo generator's, each linked under many ids


def scale_set(root: Path, n: int) -> None:
    """A flat Cornell-format set of ``n`` images in ``root`` (ids ``pcd00000`` ...): the demo
    generator's first ``SCENES`` scenes (640 x 480, with their labels), written once each and
    hard-linked under the other ids -- ``n`` files to list, parse and decode, in seconds and
    without ``n`` times the disk."""
    from grasp_viz import demo

    scenes = root / "scenes"
    demo.generate(scenes, n_images=min(n, SCENES))
    for i in range(n):
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            os.link(scenes / f"pcd{i % SCENES:04d}{suffix}", root / f"pcd{i:05d}{suffix}")
    shutil.rmtree(scenes)


def resident_mb() -> float:
    """This process's resident memory now (Linux ``VmRSS``), MB."""
    status = Path("/proc/self/status").read_text()
    return int(next(line for line in status.splitlines() if line.startswith("VmRSS:")).split()[1]) / 1024


def scale_timings(sizes: list[int], detector: Detector, score_limit: int) -> Iterator[str]:
    """For each size: open the set (list, parse every label file, read every PNG header) and
    build the session; show the first image (decode, inference, scoring); score the first
    ``score_limit`` images as the background scorer does (``Session.result``), filling the
    disk cache; then reopen as a new process would (new session, same cache) and read those
    results back, with ``scored`` timed beside it (the full per-image comparison the app
    draws from). Resident memory after each step. Yields three lines per size, as measured."""
    import tempfile

    from grasp_viz.session import Session, open_entries

    runs = []
    predict = detector.predict
    counted = copy.copy(detector)
    counted.predict = lambda *args, **kwargs: runs.append(1) or predict(*args, **kwargs)
    for n in sizes:
        with tempfile.TemporaryDirectory() as folder:
            root, cache = Path(folder) / "data", Path(folder) / "cache"
            root.mkdir()
            tic = time.perf_counter()
            scale_set(root, n)
            made = time.perf_counter() - tic
            rss = [resident_mb()]
            tic = time.perf_counter()
            session = Session(open_entries(root), counted, cache_dir=cache)
            opened = time.perf_counter() - tic
            tic = time.perf_counter()
            first = session.entries[0].id
            session.image(first)
            session.scored(first)
            shown = time.perf_counter() - tic
            rss.append(resident_mb())
            ids = [e.id for e in session.entries[:score_limit]]
            tic = time.perf_counter()
            for id in ids:
                session.result(id)
            scoring = time.perf_counter() - tic
            rss.append(resident_mb())
            del session
            before = len(runs)
            tic = time.perf_counter()
            reopened = Session(open_entries(root), counted, cache_dir=cache)
            reopen_open = time.perf_counter() - tic
            tic = time.perf_counter()
            for id in ids:
                reopened.result(id)
            hit = (time.perf_counter() - tic) / len(ids)
            tic = time.perf_counter()
            for id in ids:
                reopened.scored(id)
            full = (time.perf_counter() - tic) / len(ids)
            rss.append(resident_mb())
            yield (f"7. scale, {n} images (made in {made:.1f} s): open {opened:.2f} s, first image shown "
                   f"{shown:.2f} s; scoring {len(ids) / scoring:.1f} images/s over {len(ids)}")
            yield (f"{'':<4}reopen: open {reopen_open:.2f} s, cache hits {1e3 * hit:.2f} ms/image "
                   f"(scored: {1e3 * full:.2f} ms/image), network runs {len(runs) - before}; the {n} images "
                   f"at those rates: scoring {n * scoring / len(ids):.0f} s, reopen {n * hit:.1f} s")
            yield (f"{'':<4}resident memory: {rss[0]:.0f} MB before opening, {rss[1]:.0f} MB with the first "
                   f"image, {rss[2]:.0f} MB after scoring, {rss[3]:.0f} MB after the reopen")
            del reopened


def main(dataset_root: Path, checkpoint: Path | None, repeats: int, threads: int, retrain: bool = False,
         scale: list[int] | None = None, score_limit: int = 200) -> None:
    if checkpoint is None and not DEFAULT_CHECKPOINT.exists():
        print("no checkpoint: timing an untrained MobileNetV2 FCGN (same work per image)")
        detector = Detector(FCGN().eval(), AnchorConfig(), {})
    else:
        detector = Detector.load(checkpoint)
    if scale:
        torch.set_num_threads(threads)
        print(f"grasp-viz bench --scale {' '.join(map(str, scale))} ({threads} threads, "
              f"scoring the first {score_limit} images of each)")
        for row in scale_timings(scale, detector, score_limit):
            print(row, flush=True)
        return
    print(f"grasp-viz bench on {dataset_root} ({threads} threads, medians of {repeats} interleaved runs)")
    for row in run(open_cornell(dataset_root), detector, repeats, threads=threads):
        print(row, flush=True)
    for row in app_timings(dataset_root, detector, repeats):
        print(row, flush=True)
    if retrain:
        for row in retrain_timings(dataset_root, Path(checkpoint or DEFAULT_CHECKPOINT)):
            print(row, flush=True)
