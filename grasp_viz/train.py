"""Train FCGN (Zhou et al. 2018) on a Cornell-format dataset, on the CPU.

    grasp-viz train --dataset ../shared/data/cornell --split object --fold 0 --iterations 2000
    torchrun --nproc_per_node 2 -m grasp_viz.cli train ...    # data-parallel (DDP), rank 0 writes

Reads top to bottom: config, the train/validation/test ids, the model and optimiser,
``get_lr``, the loop. Model selection uses a validation part carved out of the training
folds, never the test fold (the co-author's configs kept the best checkpoint *on the test
fold*; docs/fcgn-reference.md, Sec. 9).

Deviation from the paper: the default optimiser is AdamW, not SGD. On 8 demo images, 40
full-network steps from ImageNet weights left the classification loss of SGD (momentum 0.9)
at 2.31 / 2.54 / 2.20 for lr 0.01 / 0.003 / 0.001 -- 2.25 is a classifier that tells nothing
apart at 3 negatives per positive -- while Adam(W) at lr 1e-4 / 3e-4 reached 0.09 / 0.11.
A CPU affords a few thousand iterations, not the tens of thousands SGD needs here.
``--optimizer sgd --lr 0.002`` runs the paper-era recipe.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from grasp_viz.anchors import AnchorConfig, default_angles
from grasp_viz.augment import MAX_ANGLE, MAX_SHIFT
from grasp_viz.cornell import open_cornell
from grasp_viz.crops import crop_items, open_crops
from grasp_viz.data import GraspDataset, collate, cornell_items, image_hash
from grasp_viz.detector import Detector, checkpoint_dict, load_weights, nonfinite, read_checkpoint, resolve_device
from grasp_viz.evaluate import evaluate_items
from grasp_viz.labels import LabelStore
from grasp_viz.loss import ALPHA, NEG_POS_RATIO, box_quality, fcgn_loss, hard_negatives, nearby_targets, not_wrong, targets
from grasp_viz.matching import UNMATCHED
from grasp_viz.network import FCGN, load_imagenet
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import fit_on
from grasp_viz.verify import fit_on as fit_verifier
from grasp_viz.splits import find_object_map, image_folds, object_folds, read_object_map

# torchvision's MobileNetV2 ImageNet file; see README "ImageNet weights" for how to get it.
DEFAULT_WEIGHTS = os.environ.get("GRASP_VIZ_WEIGHTS")


@dataclass
class TrainConfig:
    dataset: Path = DEMO_ROOT
    split: str = "image"  # "image" or "object": how folds are made
    fold: int | None = None  # the test fold (0-based), left out of training; None: train on all
    folds: int = 5
    objects: Path | None = None  # object map (z.txt format); default: found in the dataset root
    crops: Path | None = None  # augmented 224 px Cornell crops, added to the training side only
    extra: tuple[Path, ...] = ()  # more Cornell roots (e.g. the demo set), training side only
    labels: Path | None = None  # a labels directory: train and validate on the corrected positives
    init: Path | None = None  # start from this checkpoint's weights (fine-tuning), not ImageNet
    log: Path | None = None  # append one JSON line per iteration (step, losses): live progress
    val_fraction: float = 0.1  # of the training images, for model selection
    # Train on 1 / subsample of the training images of ``dataset`` (the crops and extra roots
    # stay whole): a learning curve, what more labelled images would buy. The part kept is made
    # as the folds are (object-wise keeps objects whole); test and validation do not change.
    subsample: int = 1
    backbone: str = "mobilenet_v2"
    pretrained: Path | None = Path(DEFAULT_WEIGHTS) if DEFAULT_WEIGHTS else None
    anchor_size: float = 54.0  # the paper's 54 x 54
    k: int = 6  # anchor angles per cell
    # Input pixels per feature-map cell: 32, the paper's 10 x 10 map at 320 px; 16, a 20 x 20 map
    # from the same backbone with its last stage dilated (network.py; not the paper's).
    output_stride: int = 32
    anchor_offset: float = 0.0  # turn the k anchor angles (deg); 90/k: 0 and 90 at bin centres (not the paper's)
    # Share of each batch drawn from the full images (dataset and extra roots) rather than the
    # crops; None: every training image as often as any other (crops are then 95 % of Cornell's).
    full_share: float | None = None
    # Also match a GT this many degrees from its bin's border to the anchor across it (matching.match;
    # not the paper's, which has one positive per GT).
    border_positives: float = 0.0
    cell_positives: float = 0.0  # px: likewise a GT centre this close to its cell's border, for the cell across it
    ignore_correct: bool = False  # mine no negative whose decoded box passes the metric (loss.not_wrong; not the paper's)
    # Batch norms as a fixed affine map: their statistics and scales stay those of the start
    # (ImageNet's), as in the co-author's later code; the paper's code trains them. Training
    # statistics are those of batches of 8, 95 % crops; the test images are full scenes.
    freeze_bn: bool = False
    # Weight of a listwise ranking term (loss.rank_loss: a softmax over each image's anchors,
    # the positives as the target) beside eqs. (3)-(5); 0: the paper's loss.
    rank_loss: float = 0.0
    # A positive's classification target is its decoded box's Jaccard with its GT, not 1
    # (loss.box_quality: an IoU-aware score; not the paper's).
    quality_target: bool = False
    # The regression term's weight, and divisors of its residuals (loss.fcgn_loss; None: the paper's
    # un-normalised offsets). The co-author's code: reg_weight 2, target_std (0.1, 0.1, 0.2, 0.2, 0.1).
    reg_weight: float = ALPHA
    target_std: tuple[float, float, float, float, float] | None = None
    # px: a positive regresses onto the nearest of the GTs of its bin within this radius of its
    # centre (loss.nearby_targets), not only onto its matched GT; 0: the paper's.
    nearby_radius: float = 0.0
    max_shift: float = MAX_SHIFT  # augmentation: crop shift in px on each axis (Sec. V-A: 50)
    max_angle: float = MAX_ANGLE  # augmentation: rotation in degrees (Sec. V-A: 15)
    iterations: int = 2000
    batch_size: int = 8
    optimizer: str = "adamw"  # or "sgd" (the paper's, momentum below); see the module docstring
    lr: float = 3e-4
    momentum: float = 0.9  # SGD only
    weight_decay: float = 5e-4
    # "cosine" to 0 at the last step: the weights shipped are annealed ones. "inverse", lr / (1 +
    # gamma * step) as the paper-era code, halves the lr by step 5,000 and never anneals.
    schedule: str = "cosine"
    gamma: float = 2e-4
    warmup: int = 50  # linear warm-up steps: SGD at full lr on fresh heads can diverge
    eval_every: int = 200
    seed: int = 0  # of the folds and the validation part; of training too unless train_seed is set
    train_seed: int | None = None  # initialisation, augmentation and batch order: reruns on the same split
    threads: int = 2
    device: str = "auto"  # "auto": CUDA when there is a GPU (bf16 autocast there), else the CPU
    # Decay of an exponential moving average of the weights, validated and saved as ema.pt beside
    # the raw ones (0: none, as in the paper; ~0.998 smooths the last few hundred steps).
    ema: float = 0.0
    # At the end, fit the re-ranker of each image's 10 best candidates (rerank.py) and the
    # verifier of the 3 best (verify.py; neither the paper's) on the full training images, into
    # every checkpoint written: Detector applies them.
    rerank: bool = True
    out: Path = Path("runs/latest")
    resume: Path | None = None
    progress: bool = True

    def anchors(self) -> AnchorConfig:
        return AnchorConfig(stride=self.output_stride, size=self.anchor_size,
                            angles=default_angles(self.k, self.anchor_offset))


def config_dict(cfg: TrainConfig) -> dict:
    """``cfg`` as a checkpoint records it (paths as strings)."""
    config = {key: str(value) if isinstance(value, Path) else value for key, value in asdict(cfg).items()}
    config["extra"] = [str(root) for root in cfg.extra]
    config["target_std"] = None if cfg.target_std is None else [float(s) for s in cfg.target_std]
    return config


def split_ids(cfg: TrainConfig, ids: list[str]) -> tuple[list[str], list[str], list[str]]:
    """``(train, val, test)``: the test fold (if any), then a validation part of the rest,
    made the same way as the folds (object-wise keeps objects whole); with ``subsample`` K, the
    training images are then cut the same way into K parts and the first kept."""
    if cfg.split not in ("image", "object"):
        raise ValueError(f"split must be 'image' or 'object', not {cfg.split!r}")
    if cfg.subsample < 1:
        raise ValueError(f"subsample must be 1 or more, not {cfg.subsample}")
    if cfg.split == "object":
        object_of = read_object_map(cfg.objects or find_object_map(cfg.dataset))
        make = lambda ids, k, seed: object_folds(ids, object_of, k, seed)  # noqa: E731
    else:
        make = image_folds
    test = []
    if cfg.fold is not None:
        folds = make(ids, cfg.folds, cfg.seed)
        if not 0 <= cfg.fold < cfg.folds:
            raise ValueError(f"fold {cfg.fold} is not in 0..{cfg.folds - 1}")
        test = folds[cfg.fold]
    rest = [i for i in ids if i not in set(test)]
    val = make(rest, max(2, round(1 / cfg.val_fraction)), cfg.seed)[0] if cfg.val_fraction > 0 else []
    train = [i for i in rest if i not in set(val)]
    if cfg.subsample > 1:
        try:
            train = make(train, cfg.subsample, cfg.seed)[0]
        except ValueError as error:  # more parts than training images (or objects)
            raise ValueError(f"subsample {cfg.subsample}: the {len(train)} training images cannot be cut "
                             f"into that many parts ({error})") from error
    return train, val, test


def get_lr(cfg: TrainConfig, step: int) -> float:
    # 1) linear warm-up, 2) the paper-era inverse decay lr0 / (1 + gamma * n), or cosine to 0
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "inverse":
        return cfg.lr / (1 + cfg.gamma * step)
    if cfg.schedule == "cosine":
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.iterations))
    raise ValueError(f"schedule must be 'inverse' or 'cosine', not {cfg.schedule!r}")


def machine(device: torch.device, world: int = 1) -> dict:
    """What a run's floating-point results depend on besides its settings: the torch version,
    the CPU kernels ATen dispatches to (``AVX2``, ``AVX512``, ...), the thread count, the
    device and the number of DDP processes (each its own batch). The same settings repeat a run
    bit for bit only where all of these are the same: in the recipe's first steps, 1 thread
    against 2 differ from the first loss on, and AVX2 kernels against AVX512 from the second,
    by more at each step: a rerun on another machine is a new trajectory, and its folds may
    score otherwise (model/README.md, "Reruns")."""
    return {"torch": str(torch.__version__), "cpu": torch.backends.cpu.get_cpu_capability(),
            "threads": torch.get_num_threads(), "device": str(device), "processes": world}


def describe_machine(machine) -> str:
    """``machine``'s dict in words, for messages; ``?`` for what a record edited by hand lacks."""
    m = machine if isinstance(machine, dict) else {}
    threads, processes = m.get("threads", "?"), m.get("processes", 1)
    return (f"torch {m.get('torch', '?')}, {m.get('cpu', '?')} kernels, {threads} thread{'s' * (threads != 1)}, "
            f"{m.get('device', '?')}" + (f", {processes} processes" if processes != 1 else ""))


def batch_indices(n: int, batch_size: int, seed: int, full: int | None = None, full_share: float | None = None):
    """Endless batches of indices into ``n`` items, shuffled; a new permutation each epoch. With
    ``full_share``, each batch holds ``round(full_share * batch_size)`` of the first ``full``
    items (the full images) and the rest from the others (the crops), each pool in its own
    endless permutations. Indices only, so a resumed run skips batches without loading them."""
    rng = np.random.default_rng(seed)
    if full_share is None:
        while True:
            order = rng.permutation(n)
            for start in range(0, n - batch_size + 1, batch_size):
                yield order[start:start + batch_size]

    def endless(pool: np.ndarray):
        while True:
            yield from rng.permutation(pool)
    k = round(full_share * batch_size)
    fulls, crops = endless(np.arange(full)), endless(np.arange(full, n))
    while True:
        yield [next(fulls) for _ in range(k)] + [next(crops) for _ in range(batch_size - k)]


def batches(dataset: GraspDataset, batch_size: int, seed: int, full: int | None = None,
            full_share: float | None = None, skip: int = 0):
    """``batch_indices`` loaded and collated, after skipping the first ``skip`` batches."""
    for indices in itertools.islice(batch_indices(len(dataset), batch_size, seed, full, full_share), skip, None):
        yield collate([dataset[i] for i in indices])


def train(cfg: TrainConfig) -> Path:
    """Train; returns the path of the best checkpoint (by validation top-1, the later on ties;
    without a validation part, the last)."""
    for name in ("iterations", "batch_size", "eval_every"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, not {getattr(cfg, name)}")
    if not cfg.nearby_radius >= 0:
        raise ValueError(f"--nearby-radius must be 0 or more px, not {cfg.nearby_radius}")
    if not cfg.reg_weight >= 0 or cfg.target_std is not None and (
            len(cfg.target_std) != 5 or not all(0 < s < float("inf") for s in cfg.target_std)):
        raise ValueError(f"--reg-weight must be 0 or more and --target-std 5 positive numbers, not "
                         f"{cfg.reg_weight} and {cfg.target_std}")
    # Checkpoints first: a bad file is an error before minutes of loading images.
    init = read_checkpoint(cfg.init) if cfg.init is not None else None
    resume = read_checkpoint(cfg.resume, resumable=True) if cfg.resume is not None else None
    torch.set_num_threads(cfg.threads)
    train_seed = cfg.seed if cfg.train_seed is None else cfg.train_seed
    torch.manual_seed(train_seed)
    data = open_cornell(cfg.dataset)
    train_ids, val_ids, test_ids = split_ids(cfg, data.ids)
    store = LabelStore.existing(cfg.labels, data) if cfg.labels is not None else None
    train_items = full_images(cfg, data, train_ids, store)
    full = len(train_items)  # full images first, then the crops
    if cfg.crops is not None:
        train_items += crop_items(open_crops(cfg.crops))
    if cfg.full_share is not None and not (0 <= cfg.full_share <= 1 and (full or cfg.full_share == 0)
                                           and (len(train_items) > full or cfg.full_share == 1)):
        raise ValueError(f"--full-share {cfg.full_share}: needs a share in [0, 1] and images on both sides "
                         f"({full} full images, {len(train_items) - full} crops)")
    if len(train_items) < cfg.batch_size:  # batches() would never yield a batch: a silent hang
        raise ValueError(f"{cfg.dataset}: {len(train_items)} training images, fewer than the batch size "
                         f"{cfg.batch_size}")
    val_items = cornell_items(data, val_ids, store)
    anchors = cfg.anchors()

    model = FCGN(cfg.backbone, k=anchors.k, output_stride=anchors.stride)
    if init is not None:
        load_weights(model, init, cfg.init)
    elif cfg.pretrained is not None and resume is None:
        load_imagenet(model, cfg.pretrained)
    # channels_last: oneDNN's depthwise convolutions train ~10x faster in it on the CPU
    # (MobileNetV2, batch 8 at 320 px, forward + backward: 0.65 s against 7.1 s).
    device = resolve_device(cfg.device)
    rank, world = distributed_start(device)
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    here = machine(device, world)
    lead = rank == 0  # only the first process logs, validates and writes checkpoints
    net = model.to(device, memory_format=torch.channels_last)
    frozen = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)] if cfg.freeze_bn else []
    for module in frozen:  # before DDP and the optimiser: no gradient is ever made for them
        module.requires_grad_(False)
    # DDP averages the gradients of the processes' batches: the effective batch is world x batch_size.
    model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device] if device.type == "cuda" else None) \
        if world > 1 else net
    decay = [p for n, p in net.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in net.named_parameters() if p.ndim <= 1]  # biases and BN
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "adamw":
        optimizer = torch.optim.AdamW(groups, lr=cfg.lr)
    elif cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum)
    else:
        raise ValueError(f"optimizer must be 'adamw' or 'sgd', not {cfg.optimizer!r}")
    start, history, best = 0, [], None
    if resume is not None:
        load_weights(net, resume, cfg.resume)
        try:
            optimizer.load_state_dict(resume["optimizer"])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{cfg.resume}: its optimizer state does not fit this run ({error})") from error
        start, history, best = resume["step"], resume.get("history", []), resume.get("best")
        if start >= cfg.iterations:
            raise ValueError(f"{cfg.resume}: it is at step {start}; --iterations {cfg.iterations} leaves nothing to train")
        if lead and resume.get("machine", here) != here:
            print(f"{cfg.resume} trained on {describe_machine(resume['machine'])}, this run is on "
                  f"{describe_machine(here)}: the steps from here round differently, so the run will not repeat "
                  "an uninterrupted one bit for bit", flush=True)
    # torch's EMA of parameters and buffers (BN statistics too): its first update copies the weights.
    ema = torch.optim.swa_utils.AveragedModel(net, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema),
                                              use_buffers=True) if cfg.ema > 0 else None
    if ema is not None and resume is not None and "ema" in resume:
        ema.load_state_dict(resume["ema"])

    cfg.out.mkdir(parents=True, exist_ok=True)
    config = config_dict(cfg)
    ids = {"train": train_ids, "val": val_ids, "test": test_ids}
    # by content, whatever the path; a fine-tune has also trained on what its --init trained on
    trained_on = sorted({image_hash(item.image) for item in train_items} | set((init or {}).get("trained_on", [])))

    def diverged(step: int, why: str) -> ValueError:
        return ValueError(f"training diverged at step {step}: {why}; stopped, {cfg.out} keeps only checkpoints "
                          "from before (a lower --lr may help)")

    def save(name: str, step: int, metrics: dict, resumable: bool, weights: torch.nn.Module = net,
             augmentation: list | None = None) -> Path:
        bad = nonfinite(weights.state_dict())
        if bad:  # a step can turn the weights inf with a finite loss; keep the good checkpoint
            raise diverged(step, f"{len(bad)} weight tensors are not finite, e.g. {bad[0]}")
        path = cfg.out / name
        checkpoint = checkpoint_dict(weights, anchors, config=config, ids=ids, step=step, metrics=metrics,
                                     history=history, best=best, trained_on=trained_on, machine=here)
        if resumable:  # the optimiser state doubles the file; best.pt is for inference only
            checkpoint["optimizer"] = optimizer.state_dict()
            if ema is not None:
                checkpoint["ema"] = ema.state_dict()
            # every process's augmentation generator: --resume then draws what the run would have
            checkpoint["augmentation"] = augmentation
        write_checkpoint(checkpoint, path)
        return path

    data_seed = train_seed if rank == 0 else [train_seed, rank]  # each process its own batches
    dataset = GraspDataset(train_items, train=True, seed=data_seed, max_shift=cfg.max_shift, max_angle=cfg.max_angle)
    if resume is not None and len(resume.get("augmentation") or ()) == world:
        dataset.rng.bit_generator.state = resume["augmentation"][rank]
    elif resume is not None and lead:  # an older file, or another number of processes
        print(f"{cfg.resume}: no augmentation state for {world} process(es); the resumed run draws new "
              "augmentations, not those of an uninterrupted run", flush=True)
    stream = batches(dataset, cfg.batch_size, data_seed, full, cfg.full_share, skip=start)
    bar = tqdm(range(start, cfg.iterations), initial=start, total=cfg.iterations, disable=not (cfg.progress and lead),
               desc="train", unit="it")
    model.train()
    for module in frozen:  # eval: normalise with the running statistics and never update them
        module.eval()
    tic = time.perf_counter()
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = get_lr(cfg, step)
        images, gts = next(stream)
        # bf16 autocast on a GPU (no loss scaling needed); the CPU trains in float32
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            outputs = model(images.to(device).contiguous(memory_format=torch.channels_last))
        outputs = {key: value.float() if torch.is_tensor(value) else value for key, value in outputs.items()}
        matches, deltas = targets(gts, outputs["grid"], anchors, cfg.border_positives, cfg.cell_positives)  # the matching runs on the CPU
        nearby = nearby_targets(gts, matches, outputs["grid"], anchors, cfg.nearby_radius) if cfg.nearby_radius else None
        matches, deltas = matches.to(device), deltas.to(device)
        ignore = None
        if cfg.ignore_correct:  # checked among the 2 x 3N hardest: where the mining looks
            positive = matches != UNMATCHED
            score = (outputs["logits"][..., 1] - outputs["logits"][..., 0]).detach()
            ignore = not_wrong(outputs, gts, anchors, hard_negatives(score, positive, 2 * NEG_POS_RATIO))
        quality = box_quality(outputs, gts, matches, anchors) if cfg.quality_target else None
        losses = fcgn_loss(outputs, matches, deltas, ignore, cfg.rank_loss, quality, cfg.reg_weight, cfg.target_std,
                           nearby)
        if not all_agree(torch.isfinite(losses["loss"]), world):  # stop before the step spreads it into every weight
            raise diverged(step + 1, f"the loss is {losses['loss'].item()}, not finite")
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()
        if ema is not None:
            ema.update_parameters(net)
        record = {"step": step + 1, **{k: v.item() for k, v in losses.items()}, "lr": get_lr(cfg, step)}
        bar.set_postfix(loss=f"{record['loss']:.3f}", cls=f"{record['cls']:.3f}", reg=f"{record['reg']:.4f}")
        history.append(record)  # before best.pt is saved below, so its history ends at its own step
        checkpointed = (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.iterations
        # a collective, so every process calls it at the same steps
        augmentation = gather(dataset.rng.bit_generator.state, world) if checkpointed else None
        if lead and checkpointed:
            record["val"] = validate(net, anchors, val_items)
            if ema is not None:
                record["val_ema"] = validate(ema.module, anchors, val_items)
            record["images_per_s"] = cfg.batch_size * cfg.eval_every / (time.perf_counter() - tic)
            # Ties go to the later step: a top-1 over a few images moves in steps of 1/n, so a
            # tie says nothing, while the later weights have trained longer. (Keeping the first,
            # as before, kept step-100 models of 300-step cross-validation runs: 63.0 % against
            # 76.0 % for their last steps, image-wise; model/README.md.)
            if val_items and (best is None or record["val"] >= best["val"]):
                best = {"step": step + 1, "val": record["val"]}
                save("best.pt", step + 1, {"val_top1": record["val"]}, resumable=False)
            bar.write(f"step {step + 1}: loss {record['loss']:.3f}  val top-1 {record['val']:.3f}"
                      f"  ({record['images_per_s']:.1f} img/s)")
            # resumable at every validation: a killed run loses at most eval_every steps
            save("last.pt", step + 1, {"val_top1": record["val"]}, resumable=True, augmentation=augmentation)
            tic = time.perf_counter()
        if lead and cfg.log is not None:
            with open(cfg.log, "a") as log:
                log.write(json.dumps(record) + "\n")
    if world > 1:
        distributed_end(net, world, lead)
    if lead and ema is not None:  # last.pt: the loop's last step wrote it
        save("ema.pt", cfg.iterations, {"val_top1": history[-1].get("val_ema")}, resumable=False, weights=ema.module)
    if lead and cfg.rerank:
        add_rerankers(cfg, train_items[:full])
    return cfg.out / "best.pt" if best is not None else cfg.out / "last.pt"


def full_images(cfg: TrainConfig, data, train_ids: list[str], store: LabelStore | None) -> list:
    """The full images a run trains on (``data.Item``): its training ids of ``cfg.dataset``
    (against the corrected labels of ``store``) and every image of the ``cfg.extra`` roots."""
    items = cornell_items(data, train_ids, store)
    for root in cfg.extra:
        extra = open_cornell(root)
        items += cornell_items(extra, extra.ids)
    return items


def write_checkpoint(checkpoint: dict, path: Path) -> None:
    """``torch.save`` to a temporary file, then ``os.replace``: a crash mid-save leaves the old file."""
    torch.save(checkpoint, path.with_suffix(".tmp"))
    os.replace(path.with_suffix(".tmp"), path)


def add_rerankers(cfg: TrainConfig, items: list | None = None) -> None:
    """Fit the re-ranker (``rerank.fit_on``) and the verifier (``verify.fit_on``) of each
    checkpoint in ``cfg.out`` that lacks them, on ``items`` (default: the run's
    ``full_images``), and store them in the file. Every save of weights drops both
    (``checkpoint_dict`` has neither), so one found was fitted on its file's weights; a run
    killed while fitting gets the rest at its next call."""
    paths = [cfg.out / name for name in ("best.pt", "last.pt", "ema.pt") if (cfg.out / name).exists()]
    missing = [(path, checkpoint) for path in paths
               if not {"reranker", "verifier"} <= (checkpoint := read_checkpoint(path)).keys()]
    if not missing:
        return
    if items is None:
        data = open_cornell(cfg.dataset)
        items = full_images(cfg, data, split_ids(cfg, data.ids)[0],
                            LabelStore.existing(cfg.labels, data) if cfg.labels is not None else None)
    if not items:  # crops alone: nothing of the benchmark's kind to fit on
        return
    fitted = []  # (state_dict, reranker, verifier): best.pt is often last.pt's weights, fitted once
    for path, checkpoint in missing:
        state = checkpoint["state_dict"]
        same = next((f for f in fitted if f[0].keys() == state.keys() and all(torch.equal(f[0][k], state[k]) for k in state)),
                    None)
        detector = Detector.load(path, cfg.device, rerank=False) if same is None else None
        if "reranker" not in checkpoint:
            checkpoint["reranker"] = same[1] if same is not None else fit_on(detector, items).to_json()
        if "verifier" not in checkpoint:
            verifier = same[2] if same is not None else fit_verifier(detector, items, cfg.train_seed or 0)
            if verifier is not None:  # None: no item has a label to jitter
                checkpoint["verifier"] = verifier if same is not None else verifier.state_dict()
        fitted.append((state, checkpoint["reranker"], checkpoint.get("verifier")))
        write_checkpoint(checkpoint, path)
    print(f"re-ranker and verifier fitted on the {len(items)} full training images into "
          f"{', '.join(path.name for path, _ in missing)}", flush=True)


# What a run may change between calls without being another experiment.
RUN_ONLY = ("out", "resume", "log", "progress", "threads", "device")


def same_setting(there, here) -> bool:
    """Whether a saved setting and this call's are the same: equal, or paths that name the
    same file from here (a relative and an absolute name of one folder); lists element by element."""
    if isinstance(there, list) and isinstance(here, list):
        return len(there) == len(here) and all(map(same_setting, there, here))
    return there == here or (isinstance(there, str) and isinstance(here, str)
                             and os.path.realpath(there) == os.path.realpath(here))


def saved_run(cfg: TrainConfig) -> dict | None:
    """The last checkpoint an earlier call left in ``cfg.out``, ``None`` where there is none.

    Raises:
        ValueError: it is a run with other settings (naming the file and them).
    """
    last = cfg.out / "last.pt"
    if not last.exists():
        return None
    saved = read_checkpoint(last, resumable=True)
    # A run saved before an option existed ran with its default (the paper's behaviour).
    there = {**config_dict(TrainConfig()), **saved["config"]}
    differ = [f"{key} {there[key]!r} there, {value!r} here" for key, value in config_dict(cfg).items()
              if key not in RUN_ONLY and not same_setting(there[key], value)]
    if differ:
        raise ValueError(f"{last} is a run with other settings ({'; '.join(differ)}): give another --out")
    return saved


def train_or_resume(cfg: TrainConfig) -> Path:
    """``train(cfg)``, or carry on from what an earlier call left in ``cfg.out`` (``cv`` and
    ``tune`` call it per run): a finished run is kept as it is, a cut one (killed, or out of
    time) resumes from its ``last.pt``, which training rewrites at every validation. Returns
    the checkpoint kept by validation, as ``train`` does.

    Raises:
        ValueError: ``cfg.out`` holds a run with other settings (naming the file and them).
    """
    saved = saved_run(cfg)
    if saved is None:
        return train(cfg)
    last = cfg.out / "last.pt"
    if saved["step"] < cfg.iterations:
        print(f"resuming {last} at step {saved['step']} of {cfg.iterations}", flush=True)
        return train(replace(cfg, resume=last))
    print(f"{last} has finished its {cfg.iterations} steps: kept, not retrained", flush=True)
    if cfg.rerank:  # a run cut while it fitted them
        add_rerankers(cfg)
    return cfg.out / "best.pt" if saved.get("best") is not None else last


def distributed_start(device: torch.device) -> tuple[int, int]:
    """``(rank, world size)``: one process of ``torchrun --nproc_per_node N`` (its environment
    says so; gloo on the CPU, NCCL on GPUs), or ``(0, 1)`` for a plain run."""
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if world > 1 and not torch.distributed.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world


def gather(value, world: int) -> list:
    """``[value of process 0, ..., of process world - 1]`` (a picklable value)."""
    if world == 1:
        return [value]
    values = [None] * world
    torch.distributed.all_gather_object(values, value)
    return values


def all_agree(flag: torch.Tensor, world: int) -> bool:
    """``flag`` on every process (one process's NaN must stop all, or the others wait forever)."""
    if world > 1:
        flag = flag.float().reshape(1)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MIN)
    return bool(flag.item())


def distributed_end(net: FCGN, world: int, lead: bool) -> None:
    """Check that every process ends with the same weights (DDP keeps them in step; a
    difference is a bug, not noise), then leave the process group. The BatchNorm statistics
    are not compared: DDP hands rank 0's to all at every step, then each updates its own with
    its batch; the checkpoint holds rank 0's."""
    digest = hashlib.sha1(b"".join(p.detach().cpu().numpy().tobytes() for p in net.parameters())).hexdigest()
    digests = [None] * world
    torch.distributed.all_gather_object(digests, digest)
    torch.distributed.destroy_process_group()
    if len(set(digests)) != 1:
        raise RuntimeError(f"the {world} processes ended with different weights: {digests}")
    if lead:
        print(f"weights identical on {world} processes (sha1 {digest[:12]})", flush=True)


@torch.no_grad()
def validate(model: FCGN, anchors: AnchorConfig, items) -> float:
    """Top-1 accuracy (paper protocol) on ``items``; every module is back in its mode after
    (frozen batch norms stay in eval mode)."""
    if not items:
        return float("nan")
    modes = [(module, module.training) for module in model.modules()]
    model.eval()
    accuracy = evaluate_items(Detector(model, anchors, {}), items).accuracy
    for module, training in modes:
        module.train(training)
    return accuracy
