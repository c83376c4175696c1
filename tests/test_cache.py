"""The disk cache of predictions: a hit is a fresh run bit for bit, reopening runs no network,
a bad file is never trusted, and a session's memory stays bounded."""

import copy
import logging
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from grasp_viz import session as session_module
from grasp_viz.anchors import AnchorConfig
from grasp_viz.cache import PredictionCache, model_hash
from grasp_viz.cornell import load_image
from grasp_viz.detector import Detector
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import FEATURES, Reranker
from grasp_viz.verify import VerifierNet
from grasp_viz.session import Session, open_entries

IDS = ("pcd0000", "pcd0003", "pcd0006")


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    return Detector(FCGN().eval(), AnchorConfig(), {})


@pytest.fixture
def root(tmp_path):
    """Three demo images and their labels, in a folder the tests may touch."""
    root = tmp_path / "data"
    root.mkdir()
    for id in IDS:
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            shutil.copy(DEMO_ROOT / f"{id}{suffix}", root / f"{id}{suffix}")
    return root


def counted(detector):
    """A copy of the detector that counts its network runs in ``.runs``."""
    other = copy.deepcopy(detector)
    other.runs = 0
    predict = other.predict

    def run(*args, **kwargs):
        other.runs += 1
        return predict(*args, **kwargs)
    other.predict = run
    return other


def assert_same(p, q):
    for field in ("grasps", "scores", "anchors", "deltas", "inside"):
        a, b = getattr(p, field), getattr(q, field)
        assert a.dtype == b.dtype and np.array_equal(a, b), field
    assert tuple(p.grid) == tuple(q.grid)


def test_a_hit_is_the_fresh_prediction_bit_for_bit(detector, root, tmp_path):
    image = load_image(root / "pcd0000r.png")
    fresh = detector.predict(image)
    cache = PredictionCache(tmp_path / "cache", detector, full_image=False)
    assert cache.load(root / "pcd0000r.png") is None  # nothing yet, and no warning needed
    cache.save(root / "pcd0000r.png", fresh, image.shape[:2])
    hit, size = cache.load(root / "pcd0000r.png")
    assert_same(hit, fresh)
    assert size == (480, 640)
    assert [p.suffix for p in cache.folder.iterdir()] == [".npz"]  # written atomically: no temporary file left


def by_rank(detector) -> Detector:
    """``detector`` with a re-ranker that puts the 10th best by score first."""
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("rank")] = 1.0
    return replace(detector, reranker=Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights))


def test_a_hit_holds_the_reranked_order_of_the_fresh_run_and_reranks_nothing(detector, root, tmp_path, monkeypatch):
    reranked = by_rank(detector)
    image = load_image(root / "pcd0000r.png")
    fresh = reranked.predict(image)
    assert fresh.ranked is not None and fresh.order()[0] != detector.predict(image).order()[0]
    cache = PredictionCache(tmp_path / "cache", reranked, full_image=False)
    cache.save(root / "pcd0000r.png", fresh, image.shape[:2])
    monkeypatch.setattr("grasp_viz.detector.rerank", None)  # a hit must not compute the order again
    hit, _ = cache.load(root / "pcd0000r.png")
    assert_same(hit, fresh)
    assert hit.ranked.dtype == np.int64 and hit.ranked.tolist() == fresh.ranked.tolist()
    # the same weights without the re-ranker, or with another, are other models: their own folders
    plain = PredictionCache(tmp_path / "cache", detector, full_image=False)
    other = replace(reranked, reranker=replace(reranked.reranker, weights=-reranked.reranker.weights))
    assert len({cache.folder, plain.folder, PredictionCache(tmp_path / "cache", other, False).folder}) == 3
    # so are the same weights and re-ranker with a verifier, and with another verifier
    torch.manual_seed(0)
    verified = [replace(reranked, verifier=VerifierNet().eval()) for _ in range(2)]
    hashes = {model_hash(reranked), *(model_hash(v) for v in verified)}
    assert len(hashes) == 3 and model_hash(verified[0]) == model_hash(replace(verified[0]))
    assert plain.load(root / "pcd0000r.png") is None
    path = cache._where(root / "pcd0000r.png")[0]
    arrays = dict(np.load(path))
    bad = [np.array(v, np.int64) for v in ([3, 600, 2], [3, 3], [], list(range(11)), 3)]  # out of range, twice, ...
    for ranked in bad + [np.array([3.0, 1.0])]:
        with open(path, "wb") as f:
            np.savez(f, **{**arrays, "ranked": ranked})
        assert cache.load(root / "pcd0000r.png") is None, ranked


def test_the_key_is_the_weights_the_input_and_the_image_file(detector, root, tmp_path, caplog):
    path = root / "pcd0000r.png"
    image = load_image(path)
    PredictionCache(tmp_path, detector, False).save(path, detector.predict(image), image.shape[:2])
    other = copy.deepcopy(detector)
    with torch.no_grad():
        next(other.model.parameters())[0] += 1e-3  # one weight changed: another model
    assert model_hash(other) != model_hash(detector) and model_hash(copy.deepcopy(detector)) == model_hash(detector)
    assert PredictionCache(tmp_path, other, False).load(path) is None
    assert PredictionCache(tmp_path, detector, True).load(path) is None  # the full image is another input
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))  # the image rewritten
    assert PredictionCache(tmp_path, detector, False).load(path) is None
    assert not caplog.records  # misses are silent: only bad files are worth a warning


def write_bad(kind: str, cache: PredictionCache, root, detector):
    """Replace the cached file of pcd0000 by a bad one of ``kind``."""
    target = cache._where(root / "pcd0000r.png")[0]
    if kind == "garbage":
        target.write_bytes(b"not a zip file at all")
    elif kind == "truncated":
        target.write_bytes(target.read_bytes()[:1000])
    elif kind == "another image's":
        shutil.copy(cache._where(root / "pcd0003r.png")[0], target)
    elif kind == "NaN":
        with np.load(target) as data:
            arrays = dict(data)
        arrays["grasps"][7, 2] = np.nan
        with open(target, "wb") as f:
            np.savez(f, **arrays)
    elif kind == "a re-ranked order":  # from a model with a re-ranker; this one has none
        with np.load(target) as data:
            arrays = dict(data)
        arrays["ranked"] = np.array([3, 1, 2], np.int64)
        with open(target, "wb") as f:
            np.savez(f, **arrays)
    elif kind == "wrong shape":
        with np.load(target) as data:
            arrays = dict(data)
        arrays["scores"] = arrays["scores"][:-1]
        with open(target, "wb") as f:
            np.savez(f, **arrays)
    return target


@pytest.mark.parametrize("kind", ["garbage", "truncated", "another image's", "NaN", "wrong shape", "a re-ranked order"])
def test_a_bad_cache_file_is_ignored_with_a_warning_and_rebuilt(kind, detector, root, tmp_path, caplog):
    cache_dir = tmp_path / "cache"
    first = Session(open_entries(root), counted(detector), cache_dir=cache_dir)
    results = {id: first.result(id) for id in IDS}
    cache = PredictionCache(cache_dir, detector, False)
    target = write_bad(kind, cache, root, detector)
    with caplog.at_level(logging.WARNING, logger="grasp_viz.cache"):
        assert cache.load(root / "pcd0000r.png") is None
    assert len(caplog.records) == 1 and str(target) in caplog.text and "rebuilt" in caplog.text
    again = Session(open_entries(root), counted(detector), cache_dir=cache_dir)
    for id in IDS:
        assert np.array_equal(again.result(id).top1, results[id].top1)
    assert again.detector.runs == 1  # only the bad one ran again ...
    assert_same(cache.load(root / "pcd0000r.png")[0], again._prediction("pcd0000"))  # ... and is good on disk again


def test_reopening_a_dataset_runs_no_network(detector, root, tmp_path):
    cache_dir = tmp_path / "cache"
    first = Session(open_entries(root), counted(detector), cache_dir=cache_dir)
    scored = {id: first.scored(id) for id in IDS}
    assert first.detector.runs == 3
    reopened = Session(open_entries(root), counted(detector), cache_dir=cache_dir)  # another process, same weights
    for id in IDS:
        s = reopened.scored(id)
        assert_same(s.prediction, scored[id].prediction)
        assert np.array_equal(s.jaccard, scored[id].jaccard) and np.array_equal(s.matches, scored[id].matches)
    assert reopened.detector.runs == 0


def test_an_unwritable_cache_warns_once_and_scores_on(detector, root, tmp_path, caplog):
    blocker = tmp_path / "a file"
    blocker.write_text("")
    session = Session(open_entries(root), counted(detector), cache_dir=blocker)  # cannot hold folders
    with caplog.at_level(logging.WARNING, logger="grasp_viz.cache"):
        for id in IDS:
            session.result(id)
    assert session.detector.runs == 3 and len(caplog.records) == 1 and "not cached" in caplog.text


def test_memory_is_bounded_images_and_predictions_come_back_on_demand(detector, root, tmp_path, monkeypatch):
    for name in ("IMAGES_IN_MEMORY", "SCORED_IN_MEMORY", "PREDICTIONS_IN_MEMORY"):
        monkeypatch.setattr(session_module, name, 1)
    decoded = []
    monkeypatch.setattr(session_module, "load_image", lambda path: decoded.append(path.name) or load_image(path))
    session = Session(open_entries(root), counted(detector), cache_dir=tmp_path / "cache")
    first = session.scored("pcd0000").prediction
    session.scored("pcd0003")
    again = session.scored("pcd0000")  # evicted from memory: read back from the disk, not run
    assert_same(again.prediction, first)
    assert session.detector.runs == 2 and decoded == ["pcd0000r.png", "pcd0003r.png"]
    session.image("pcd0000")  # only pcd0003's pixels were kept
    assert decoded[-1] == "pcd0000r.png" and len(decoded) == 3


def test_without_a_cache_no_prediction_is_dropped(detector, root, monkeypatch):
    monkeypatch.setattr(session_module, "PREDICTIONS_IN_MEMORY", 1)
    monkeypatch.setattr(session_module, "SCORED_IN_MEMORY", 1)
    session = Session(open_entries(root), counted(detector))
    for id in IDS + IDS:
        session.scored(id)
    assert session.detector.runs == 3  # nowhere to read them back from: all kept
