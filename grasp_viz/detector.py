"""Inference: load a checkpoint once, predict grasps on RGB images.

The input protocol is the paper's (Sec. V-B): the network sees the centre 320 x 320 crop of
the image; the decoded grasps are mapped back to original-image pixels. ``full_image=True``
runs the fully convolutional network on the whole image instead (640 x 480 -> 20 x 15 cells).

Of the decoded candidates, the paper keeps only those whose four corners lie inside the
network input (``Prediction.inside``) and takes the best-scoring one as the top-1 grasp.
There is no NMS for Cornell's top-1 protocol.

Test-time augmentation (``tta=True``, not in the paper): the network also sees its input turned
and mirrored (the 8 symmetries of the square crop, the 4 flips of a full image: each moves
pixels onto pixels), and each plain candidate's score becomes the views' vote (``vote``). It
re-ranks the plain candidates and moves none of them.

A checkpoint that ``grasp-viz train`` fitted a re-ranker for (``rerank.py``, not in the paper)
orders each prediction's 10 best candidates by it (``Prediction.ranked``): the top-1 is then
the re-ranker's choice among them; one that it also fitted a verifier for (``verify.py``, not
in the paper) then sorts the 3 best of that order by the verifier's look at each box's pixels.
``Detector.load(..., rerank=False)`` keeps the paper's order: neither stage.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from grasp_viz import __version__
from grasp_viz.anchors import AnchorConfig
from grasp_viz.augment import OUT_SIZE, center_transform, invert, warp_grasps, warp_image
from grasp_viz.coder import decode
from grasp_viz.cornell import check_regular_file
from grasp_viz.geometry import half_extents
from grasp_viz.metric import agree
from grasp_viz.network import FCGN, fused
from grasp_viz.paths import MODEL_DIR
from grasp_viz.rerank import K, Reranker, rerank
from grasp_viz.verify import PICK, VerifierNet, from_state, verified

DEFAULT_CHECKPOINT = MODEL_DIR / "fcgn_mobilenet_v2.pt"
# torch warns about a pickle protocol it may not support, then read_checkpoint says in one
# line whether the file loads: the warning would only be a second, confusing line.
warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"``: CUDA when there is a GPU, else the CPU; ``"cpu"``; ``"cuda"`` (or
    ``"cuda:N"``), refused clearly where there is none. Checkpoints load on either."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: this machine has no CUDA GPU (use --device cpu or auto)")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, not {name!r}")
    return torch.device(name)


def decode_outputs(outputs: dict, anchors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw network outputs to grasps and scores in network-input pixels, float64 on the CPU:
    the rest of ``predict`` is array work on a few hundred rows, cheaper in numpy than in torch.

    Args:
        outputs: the network's, ``deltas (B, A, 5)`` and ``logits (B, A, 2)`` on any device.
        anchors: ``(A, 5)`` in network-input pixels (``InputFrame.anchors``); k: anchor angles.
    Returns:
        ``grasps (B, A, 5)``, ``scores (B, A)`` = softmax P(graspable) (in float32, as the
        network's outputs are) and the raw ``deltas (B, A, 5)``.
    """
    deltas = outputs["deltas"].double().cpu().numpy()
    scores = outputs["logits"].float().softmax(-1)[..., 1].double().cpu().numpy()
    return decode(anchors, deltas, k), scores, deltas


def input_transform(image_size: tuple[int, int], full_image: bool = False) -> np.ndarray:
    """``(2, 3)`` map from image pixels to network-input pixels: the centre 320 crop (the
    paper's protocol) or, for ``full_image``, the identity."""
    return np.array([[1.0, 0, 0], [0, 1.0, 0]]) if full_image else center_transform(image_size, OUT_SIZE)


VOTERS = 20  # each view votes with its best candidates inside the input


def vote(grasps: np.ndarray, scores: np.ndarray, inside: np.ndarray, voters: int = VOTERS) -> np.ndarray:
    """The test-time-augmentation score of view 0's candidates.

    A candidate's vote is the mean over the V views of the best score among that view's
    ``voters`` best candidates inside the input that agree with it (``metric.agree``: Jaccard
    > 0.5, angle < 15 deg), 0 for a view with none; view 0 votes with the candidate's own score. A
    grasp that every view finds keeps its score; one that only the plain view likes keeps 1/V.

    Args:
        grasps: ``(V, A, 5)`` every view's decoded candidates, all in the same pixels.
        scores: ``(V, A)`` P(graspable); inside: ``(V, A)`` bool.
    Returns:
        ``(A,)`` float64.
    """
    total = np.array(scores[0], dtype=np.float64)
    for view in range(1, len(grasps)):
        candidates = np.flatnonzero(inside[view])
        best = candidates[np.argsort(-scores[view][candidates], kind="stable")[:voters]]
        total += np.where(agree(grasps[0], grasps[view][best]), scores[view][best][None, :], 0.0).max(axis=1, initial=0.0)
    return total / len(grasps)


def tta_views(input_size: tuple[int, int]) -> list[np.ndarray]:
    """``(2, 3)`` maps of an ``(H, W)`` network input onto itself, the identity first: the 8
    turns by multiples of 90 deg about its centre, each mirrored left-right or not, of a square
    input; of another, the turns by 0 and 180 deg (90 would not keep its shape): its 4 flips."""
    h, w = input_size
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    views = []
    for turn in (0, 90, 180, 270) if h == w else (0, 180):
        cos, sin = round(math.cos(math.radians(turn))), round(math.sin(math.radians(turn)))
        for mirror in (1.0, -1.0):
            linear = np.diag([mirror, 1.0]) @ np.array([[cos, sin], [-sin, cos]], dtype=np.float64)
            views.append(np.hstack([linear, (centre - linear @ centre)[:, None]]))
    return views


@dataclass(frozen=True)
class Prediction:
    """Every anchor's decoded grasp for one image, in original-image pixels (A anchors).

    Predictions of another detector (``predictions.py``) have no anchors or offsets: there
    ``anchors`` and ``deltas`` are ``None``, ``inside`` is all true and A is their number."""

    grasps: np.ndarray  # (A, 5)
    scores: np.ndarray  # (A,) P(graspable)
    anchors: np.ndarray | None  # (A, 5) the anchor each grasp was decoded from, image pixels
    deltas: np.ndarray | None  # (A, 5) the raw offsets (tx, ty, tw, th, t_theta)
    inside: np.ndarray  # (A,) bool: all four corners inside the network input
    grid: tuple[int, int]  # (H, W) cells of the feature map the anchors sit on
    ranked: np.ndarray | None = None  # (K,) the re-ranker's order of the K best candidates (rerank.py)

    def score_order(self) -> np.ndarray:
        """Anchor indices by descending score, candidates inside the input first."""
        return np.lexsort((-self.scores, ~self.inside))

    def order(self) -> np.ndarray:
        """Anchor indices best first: the ``ranked`` ones, then the others in ``score_order``
        (without a re-ranker, ``score_order``)."""
        plain = self.score_order()
        return plain if self.ranked is None else np.concatenate([self.ranked, plain[~np.isin(plain, self.ranked)]])

    def top1(self) -> np.ndarray:
        """``(5,)`` the top-1 grasp: the paper's, the best candidate inside the input (or the best
        overall when none is inside), unless a re-ranker chose another of the best ``K``."""
        return self.grasps[self.order()[0]]


@dataclass(frozen=True)
class InputFrame:
    """Where the images of one size go in the network (``Detector.frame``): the same for each
    image of that size, worked out once and read-only."""

    matrix: np.ndarray  # (2, 3) image pixels -> network-input pixels (``input_transform``)
    inverse: np.ndarray  # (2, 3) network-input pixels -> image pixels
    size: tuple[int, int]  # (H, W) of the network input
    grid: tuple[int, int]  # (H, W) cells of the feature map
    anchors: np.ndarray  # (A, 5) float64, network-input pixels: what ``predict`` decodes from
    boxes: np.ndarray  # (A, 5) the same anchors in image pixels (``Detector.anchor_boxes``)


@dataclass
class Detector:
    model: FCGN  # the weights, as trained (checkpoints and model hashes are made from it)
    anchors: AnchorConfig
    meta: dict  # the checkpoint's config, metrics and version, for display
    tta: bool = False  # test-time augmentation: scores are the views' votes (``vote``)
    # Orders each centre-crop prediction's best candidates (``Prediction.ranked``) where there
    # is no test-time augmentation: it was fitted on plain scores of the crop (rerank.py).
    reranker: Reranker | None = None
    # Then sorts the 3 best of that order by their pixels (verify.py), on the same inputs.
    verifier: VerifierNet | None = None
    # The user's choice (``--no-rerank``: False, neither stage), kept apart from ``reranker`` and
    # ``verifier``, also None for a checkpoint without them: ``load_like`` carries it on.
    rerank: bool = True
    # What predict runs: ``model`` with its batch norms and input normalisation folded
    # (``network.fused``; it takes uint8 pixels), taken when the detector is made; a model whose
    # weights change later needs a new Detector.
    net: torch.nn.Module = field(init=False, repr=False, compare=False)
    # What predict runs for ``verifier``: the same, its batch norms folded, channels-last as its
    # patches come (``verify.patches``); about 0.6 of its time after the network (model card, Speed).
    verifier_net: torch.nn.Module | None = field(init=False, repr=False, compare=False)
    # ``frame`` per (H, W, full_image): the same for every image of a size.
    _frames: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self):
        if self.anchors.stride != self.model.stride:  # the anchors' cells would not be the feature map's
            raise ValueError(f"the anchors' stride is {self.anchors.stride} px, the network's {self.model.stride}")
        self.net = fused(self.model)
        self.verifier_net = None if self.verifier is None else \
            fused(self.verifier).to(memory_format=torch.channels_last)

    @classmethod
    def load(cls, path: str | Path | None = None, device: str = "cpu", tta: bool = False,
             rerank: bool = True) -> "Detector":
        """Load a checkpoint written by ``grasp-viz train`` (default: the shipped model) onto
        ``device`` (see ``resolve_device``), whichever device it was trained on; ``tta``: see
        the module's docstring; ``rerank``: apply the checkpoint's re-ranker and verifier, where it has them."""
        path = Path(path) if path is not None else DEFAULT_CHECKPOINT
        checkpoint = read_checkpoint(path)
        try:
            anchors = AnchorConfig(**{**checkpoint["anchors"], "angles": tuple(checkpoint["anchors"]["angles"])})
            model = FCGN(checkpoint["model"]["backbone"], k=anchors.k, output_stride=anchors.stride)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path} is not a grasp-viz checkpoint: bad model or anchors ({error})") from error
        load_weights(model, checkpoint, path)
        # channels_last: oneDNN's depthwise convolutions run faster in it (bench figure 1b)
        model.to(resolve_device(device), memory_format=torch.channels_last).eval()
        meta = {key: value for key, value in checkpoint.items() if key not in ("state_dict", "optimizer", "reranker", "verifier")}
        meta["path"] = str(path)
        reranker = Reranker.from_json(checkpoint["reranker"], path) if rerank and "reranker" in checkpoint else None
        verifier = from_state(checkpoint["verifier"], path) if rerank and "verifier" in checkpoint else None
        try:
            return cls(model, anchors, meta, tta, reranker, verifier, rerank)
        except ValueError as error:  # the model and its anchors do not fit together (__post_init__)
            raise ValueError(f"{path} is not a grasp-viz checkpoint: {error}") from error

    def load_like(self, path: str | Path) -> "Detector":
        """Another checkpoint as this one was loaded: on its device, with its test-time
        augmentation and its re-ranker choice (a retrain's model, ``serve --compare``'s B)."""
        return Detector.load(path, str(next(self.model.parameters()).device), self.tta, self.rerank)

    def grid(self, image_size: tuple[int, int], full_image: bool = False) -> tuple[int, int]:
        """The ``(H, W)`` feature grid for an image of ``image_size``: the network input over the
        stride, rounded up, as the backbone's strided convolutions give it."""
        h, w = image_size if full_image else (OUT_SIZE, OUT_SIZE)
        return math.ceil(h / self.anchors.stride), math.ceil(w / self.anchors.stride)

    def frame(self, image_size: tuple[int, int], full_image: bool = False) -> InputFrame:
        """How an ``(H, W)`` image goes in the network: worked out once per input size and
        shared by every prediction of that size, read-only."""
        key = (*image_size, full_image)
        if key not in self._frames:
            matrix = input_transform(image_size, full_image)
            inverse = invert(matrix)
            grid = self.grid(image_size, full_image)
            anchors = self.anchors.anchors(grid).double().numpy()
            frame = InputFrame(matrix, inverse, tuple(image_size) if full_image else (OUT_SIZE, OUT_SIZE), grid,
                               anchors, warp_grasps(anchors, inverse))
            for array in (frame.matrix, frame.inverse, frame.anchors, frame.boxes):
                array.flags.writeable = False
            self._frames[key] = frame
        return self._frames[key]

    def anchor_boxes(self, image_size: tuple[int, int], full_image: bool = False) -> np.ndarray:
        """``(A, 5)`` this model's anchors in the pixels of an ``(H, W)`` image: the geometry
        ``predict`` decodes from, without running the network (for the anchor and matching
        layers beside another detector's predictions); read-only."""
        return self.frame(image_size, full_image).boxes

    @torch.inference_mode()
    def predict(self, image: np.ndarray, full_image: bool = False) -> Prediction:
        """All decoded grasps of one ``(H, W, 3)`` uint8 RGB image, in its own pixels."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
        frame = self.frame(image.shape[:2], full_image)
        net_input = image if full_image else warp_image(image, frame.matrix, OUT_SIZE)
        h, w = frame.size
        views = tta_views((h, w)) if self.tta else [np.eye(2, 3)]  # the identity alone: no 8 maps to build
        # The views move pixel centres onto pixel centres: nearest-neighbour resampling is exact.
        # The first is the identity: the plain input, not resampled (nor copied, alone).
        pixels = np.stack([net_input] + [
            cv2.warpAffine(net_input, view, (w, h), flags=cv2.INTER_NEAREST) for view in views[1:]]) \
            if self.tta else net_input[None]
        # (V, 3, H, W) uint8, the bytes as they are: the fused copy's first convolution converts
        # and normalises them (network.PixelConv), in the weights' layout and on their device.
        outputs = self.net(torch.from_numpy(pixels).movedim(-1, -3))
        # A broken model's inf or NaN outputs go through as inf or NaN, as they would in torch,
        # without numpy's warnings: the callers judge them (``grasp-viz predict`` writes no JSON).
        with np.errstate(invalid="ignore", over="ignore"):
            grasps, scores, deltas = decode_outputs(outputs, frame.anchors, self.anchors.k)  # (V, A, 5), (V, A)
            # All four corners in the input's pixel area; they may touch its border, [-0.5, size - 0.5].
            reach = half_extents(grasps)  # (V, A, 2)
            inside = ((grasps[..., :2] - reach >= -0.5) & (grasps[..., :2] + reach <= np.array([w, h]) - 0.5)).all(-1)
            for v in range(1, len(views)):  # into the plain input's pixels
                grasps[v] = warp_grasps(grasps[v], invert(views[v]))
            in_image = warp_grasps(grasps[0], frame.inverse)
        prediction = Prediction(
            grasps=in_image,
            scores=vote(grasps, scores, inside) if self.tta else scores[0],
            anchors=frame.boxes,
            deltas=deltas[0],
            inside=inside[0],
            grid=frame.grid,
        )
        if self.ranked_input(full_image):
            ranked = prediction.score_order()[:K] if self.reranker is None else \
                rerank(prediction, image.shape[:2], self.reranker)
            if self.verifier is not None:
                ranked = verified(prediction, image, [self.verifier_net], ranked)
            prediction = replace(prediction, ranked=ranked)
        return prediction

    def ranked_input(self, full_image: bool = False) -> bool:
        """Whether the re-ranker and verifier order predictions of this input
        (``Prediction.ranked``): there is one of them and no test-time augmentation, and the input
        is the centre crop they were fitted on."""
        return (self.reranker is not None or self.verifier is not None) and not self.tta and not full_image

    def order_notice(self, full_image: bool = False) -> str | None:
        """The line ``eval`` and ``serve`` tell the user where the re-ranker and verifier order
        this input's predictions (``ranked_input``); ``None`` where the paper's order by score stands."""
        if not self.ranked_input(full_image):
            return None
        stages = [f"its re-ranker orders each image's {K} best candidates"] * (self.reranker is not None) \
            + [f"its verifier the {PICK} best by their pixels"] * (self.verifier is not None)
        return f"{self.meta['path']}: {', '.join(stages)} (--no-rerank: the paper's order)"


def checkpoint_dict(model: FCGN, anchors: AnchorConfig, **extra) -> dict:
    """What a checkpoint holds: weights, the model and anchor config, and ``extra``."""
    return {
        "version": __version__,
        "model": {"backbone": model.backbone_name, "k": model.k},
        "anchors": {**asdict(anchors), "angles": list(anchors.angles)},
        "state_dict": model.state_dict(),
        **extra,
    }


CHECKPOINT_KEYS = ("version", "model", "anchors", "state_dict")  # what checkpoint_dict writes
RESUME_KEYS = ("optimizer", "step")  # what train adds to last.pt


def read_checkpoint(path, resumable: bool = False) -> dict:
    """The dict of a grasp-viz checkpoint file, checked: its keys (with ``resumable``, also
    the optimiser state and step) and that every weight is finite.

    Raises:
        FileNotFoundError: no such file.
        ValueError: anything else, naming the file (one line).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    check_regular_file(path)  # a named pipe would block torch.load

    def refuse(why: str) -> ValueError:
        return ValueError(f"{path} is not a grasp-viz checkpoint: {why}")

    if path.stat().st_size == 0:
        raise refuse("the file is empty")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    # A damaged or foreign file surfaces as EOFError, RuntimeError (zip), UnpicklingError
    # (weights_only), KeyError, ... each with paragraphs of advice: keep the first sentence.
    except Exception as error:
        first = str(error).strip().split("\n")[0].split(". ")[0]
        raise refuse(f"cannot load it ({type(error).__name__}{': ' + first if first else ''})") from error
    if not isinstance(checkpoint, dict):
        raise refuse(f"it holds a {type(checkpoint).__name__}, not a dict")
    missing = [key for key in CHECKPOINT_KEYS if key not in checkpoint]
    if missing:
        plain = checkpoint and all(isinstance(value, torch.Tensor) for value in checkpoint.values())
        raise refuse(f"no {', '.join(missing)}" + ("; it is a plain state dict (ImageNet weights go to --pretrained)"
                                                   if plain else ""))
    missing = [key for key in RESUME_KEYS if resumable and key not in checkpoint]
    if missing:
        raise ValueError(f"{path} is not a grasp-viz checkpoint to resume: no {', '.join(missing)} "
                         "(a run's last.pt resumes, its best.pt does not)")
    if not isinstance(checkpoint["model"], dict) or not {"backbone", "k"} <= checkpoint["model"].keys():
        raise refuse("its model is not a dict of backbone and k")
    state = checkpoint["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(value, torch.Tensor) for value in state.values()):
        raise refuse("its state_dict is not a dict of tensors")
    bad = nonfinite(state)
    if bad:
        raise ValueError(f"{path} has non-finite (NaN/inf) weights: {', '.join(bad[:3])}"
                         + (f" and {len(bad) - 3} more" if len(bad) > 3 else ""))
    if "reranker" in checkpoint:
        Reranker.from_json(checkpoint["reranker"], path)
    if "verifier" in checkpoint:
        from_state(checkpoint["verifier"], path)
    return checkpoint


def nonfinite(state_dict: dict) -> list[str]:
    """Names of the floating tensors of ``state_dict`` that hold a NaN or an inf."""
    return [name for name, value in state_dict.items()
            if value.is_floating_point() and not torch.isfinite(value).all()]


def load_weights(model: FCGN, checkpoint: dict, path) -> None:
    """Load a ``read_checkpoint`` dict's weights into ``model``; a checkpoint of another
    backbone or number of angles is a ValueError naming the file, not pages of keys."""
    try:
        model.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        saved = checkpoint["model"]
        if (saved["backbone"], saved["k"]) != (model.backbone_name, model.k):
            raise ValueError(f"{path} holds a {saved['backbone']} FCGN with k={saved['k']}; this run builds "
                             f"{model.backbone_name} with k={model.k} (--backbone, --k)") from error
        raise ValueError(f"{path} is not a grasp-viz checkpoint: its weights do not fit a {model.backbone_name} "
                         f"FCGN with k={model.k}") from error
