from dataclasses import replace

import numpy as np
import pytest
import torch

from grasp_viz import verify
from grasp_viz.anchors import AnchorConfig
from grasp_viz.cornell import open_cornell
from grasp_viz.data import Item, cornell_items, image_hash
from grasp_viz.evaluate import evaluate_items
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector, checkpoint_dict
from grasp_viz.loss import fcgn_loss
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import fit_on
from grasp_viz.splits import image_folds, object_folds, read_object_map
from grasp_viz.train import TrainConfig, add_rerankers, get_lr, split_ids, train, train_or_resume

IDS = open_cornell(DEMO_ROOT).ids
OBJECTS = read_object_map(DEMO_ROOT / "objects.txt")


@pytest.mark.parametrize("split", ["image", "object"])
def test_split_ids_partition_with_the_test_fold_left_out(split):
    cfg = TrainConfig(split=split, fold=2, val_fraction=0.2)
    train_ids, val_ids, test_ids = split_ids(cfg, IDS)
    assert sorted(train_ids + val_ids + test_ids) == IDS
    assert not set(train_ids) & set(val_ids) and not set(train_ids) & set(test_ids)
    assert not set(val_ids) & set(test_ids) and val_ids
    folds = image_folds(IDS, 5, 0) if split == "image" else object_folds(IDS, OBJECTS, 5, 0)
    assert test_ids == folds[2]
    if split == "object":  # no object straddles train, val and test
        parts = [{OBJECTS[i] for i in part} for part in (train_ids, val_ids, test_ids)]
        assert not parts[0] & parts[1] and not parts[0] & parts[2] and not parts[1] & parts[2]


@pytest.mark.parametrize("split", ["image", "object"])
def test_subsample_keeps_a_part_of_the_training_images_and_the_same_test_and_validation(split):
    cfg = TrainConfig(split=split, fold=2, val_fraction=0.2)
    train_ids, val_ids, test_ids = split_ids(cfg, IDS)
    half, half_val, half_test = split_ids(replace(cfg, subsample=2), IDS)
    assert (half_val, half_test) == (val_ids, test_ids)
    assert set(half) < set(train_ids) and abs(len(half) - len(train_ids) / 2) <= 2
    if split == "image":  # fold 0 of 2 of the training images, as the folds are made
        assert half == image_folds(train_ids, 2, 0)[0]
    else:  # no object split between the part kept and the part left out
        assert not {OBJECTS[i] for i in half} & {OBJECTS[i] for i in set(train_ids) - set(half)}
    with pytest.raises(ValueError, match="subsample must be 1 or more, not 0"):
        split_ids(replace(cfg, subsample=0), IDS)
    with pytest.raises(ValueError, match=f"subsample 100: the {len(train_ids)} training images cannot be cut"):
        split_ids(replace(cfg, subsample=100), IDS)


def test_split_ids_without_a_fold_trains_on_all_but_validation():
    train_ids, val_ids, test_ids = split_ids(TrainConfig(val_fraction=0.1), IDS)
    assert test_ids == [] and len(val_ids) == 3 and len(train_ids) == 27


def test_learning_rate_schedule_by_hand():
    assert TrainConfig().schedule == "cosine"  # annealed by default
    cfg = TrainConfig(rerank=False, lr=0.002, warmup=10, gamma=2e-4, iterations=1000, schedule="inverse")
    assert get_lr(cfg, 0) == pytest.approx(0.0002)
    assert get_lr(cfg, 9) == pytest.approx(0.002)
    assert get_lr(cfg, 5000) == pytest.approx(0.002 / 2)  # 1 + 2e-4 * 5000 = 2
    cosine = TrainConfig(rerank=False, lr=0.01, warmup=0, schedule="cosine", iterations=100)
    assert get_lr(cosine, 50) == pytest.approx(0.005) and get_lr(cosine, 0) == pytest.approx(0.01)


def test_a_few_steps_write_a_checkpoint_that_resumes(tmp_path):
    # cosine: its lr once came back as a numpy float, which a weights_only load refuses
    cfg = TrainConfig(rerank=False, iterations=2, batch_size=2, eval_every=2, warmup=1, pretrained=None, schedule="cosine",
                      out=tmp_path, progress=False, val_fraction=0.1)
    best = train(cfg)
    checkpoint = torch.load(tmp_path / "last.pt", weights_only=True)
    assert checkpoint["step"] == 2 and len(checkpoint["history"]) == 2
    assert checkpoint["config"]["batch_size"] == 2 and checkpoint["anchors"]["size"] == 54.0
    assert set(checkpoint["ids"]["val"]) | set(checkpoint["ids"]["train"]) == set(IDS)
    kept = Detector.load(best)  # its recorded validation top-1 is what it scores on its validation images
    data = open_cornell(DEMO_ROOT)
    val = cornell_items(data, kept.meta["ids"]["val"])
    assert len(val) == 3 and kept.meta["metrics"]["val_top1"] == evaluate_items(kept, val).accuracy
    # its training images, recorded by their pixels
    assert kept.meta["trained_on"] == sorted({image_hash(data.load_image(i)) for i in kept.meta["ids"]["train"]})
    cfg.iterations, cfg.resume = 3, tmp_path / "last.pt"
    train(cfg)
    resumed = torch.load(tmp_path / "last.pt", weights_only=True)
    assert resumed["step"] == 3 and [h["step"] for h in resumed["history"]] == [1, 2, 3]


def test_a_run_records_its_machine_and_a_resume_on_another_says_it_will_not_repeat(tmp_path, capsys):
    cfg = TrainConfig(rerank=False, iterations=2, batch_size=2, eval_every=1, warmup=1, pretrained=None, out=tmp_path,
                      progress=False, val_fraction=0, threads=1)
    train(cfg)
    checkpoint = torch.load(tmp_path / "last.pt", weights_only=True)
    here = checkpoint["machine"]
    assert here["torch"] == torch.__version__ and here["threads"] == 1 and here["device"] == "cpu"
    assert here["processes"] == 1
    assert here["cpu"] in {"DEFAULT", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256"}
    torch.save({**checkpoint, "step": 1}, tmp_path / "same.pt")  # the same machine: nothing to say
    train(replace(cfg, resume=tmp_path / "same.pt"))
    assert "round differently" not in capsys.readouterr().out
    elsewhere = {**here, "cpu": "AVX-elsewhere", "threads": 8, "processes": 2}
    torch.save({**checkpoint, "step": 1, "machine": elsewhere}, tmp_path / "other.pt")
    train(replace(cfg, resume=tmp_path / "other.pt"))
    assert (f"{tmp_path / 'other.pt'} trained on torch {here['torch']}, AVX-elsewhere kernels, 8 threads, cpu, "
            f"2 processes, this run is on torch {here['torch']}, {here['cpu']} kernels, 1 thread, cpu: "
            "the steps from here round differently") in capsys.readouterr().out
    assert torch.load(tmp_path / "last.pt", weights_only=True)["machine"] == here  # where its last steps ran
    torch.save({**checkpoint, "step": 1, "machine": "edited by hand"}, tmp_path / "edited.pt")  # no traceback
    train(replace(cfg, resume=tmp_path / "edited.pt"))
    assert f"{tmp_path / 'edited.pt'} trained on torch ?, ? kernels, ? threads, ?, this run" in capsys.readouterr().out


def test_a_killed_run_resumes_to_the_weights_of_an_uninterrupted_one(tmp_path, monkeypatch):
    cfg = TrainConfig(rerank=False, iterations=4, batch_size=2, eval_every=2, warmup=1, pretrained=None, out=tmp_path / "whole",
                      progress=False, val_fraction=0.1, ema=0.5)
    train(cfg)
    whole = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)

    calls = []

    def dies_in_step_3(*args):  # the process dies after step 2's checkpoint, as under kill -9
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return fcgn_loss(*args)

    cut = replace(cfg, out=tmp_path / "cut")
    monkeypatch.setattr("grasp_viz.train.fcgn_loss", dies_in_step_3)
    with pytest.raises(KeyboardInterrupt):
        train(cut)
    monkeypatch.undo()
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["step"] == 2  # saved at the validation
    train(replace(cut, resume=tmp_path / "cut" / "last.pt"))
    resumed = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    # the same batches, augmentations, lr and optimiser state: the same numbers
    assert [h["loss"] for h in resumed["history"]] == [h["loss"] for h in whole["history"]]
    for name, tensor in whole["state_dict"].items():
        assert torch.equal(resumed["state_dict"][name], tensor), name
    ema = torch.load(tmp_path / "cut" / "ema.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(ema[n], t) for n, t in torch.load(tmp_path / "whole" / "ema.pt", weights_only=True)
               ["state_dict"].items())


def test_resume_with_nothing_left_to_train_is_refused(tmp_path):
    cfg = TrainConfig(rerank=False, iterations=2, batch_size=2, eval_every=2, warmup=1, pretrained=None, out=tmp_path,
                      progress=False, val_fraction=0)
    train(cfg)
    for iterations in (1, 2):
        with pytest.raises(ValueError, match=f"^{tmp_path}/last.pt: it is at step 2; --iterations {iterations} "
                                             "leaves nothing to train$"):
            train(replace(cfg, iterations=iterations, resume=tmp_path / "last.pt"))


def test_train_seed_changes_training_but_not_the_split(tmp_path):
    def run(out, **changes):
        cfg = TrainConfig(rerank=False, iterations=1, batch_size=2, eval_every=1, warmup=1, pretrained=None, out=tmp_path / out,
                          progress=False, val_fraction=0.2, fold=0, **changes)
        train(cfg)
        return torch.load(tmp_path / out / "last.pt", weights_only=True)

    a, b, c = run("a"), run("b"), run("c", train_seed=1)
    assert a["ids"] == b["ids"] == c["ids"]  # folds and validation part come from --seed only
    assert a["history"][0]["loss"] == b["history"][0]["loss"]  # reproducible
    assert a["history"][0]["loss"] != c["history"][0]["loss"]  # another init and batch


def test_a_validation_tie_keeps_the_later_step(tmp_path):
    # untrained heads score 0 on every validation: each evaluation ties with the one before
    cfg = TrainConfig(rerank=False, iterations=3, batch_size=2, eval_every=1, warmup=1, pretrained=None, out=tmp_path,
                      progress=False, val_fraction=0.1)
    best = train(cfg)
    vals = [h["val"] for h in torch.load(tmp_path / "last.pt", weights_only=True)["history"]]
    assert vals == [0.0, 0.0, 0.0]
    assert torch.load(best, weights_only=True)["step"] == 3


def test_best_checkpoint_history_includes_its_own_step(tmp_path):
    cfg = TrainConfig(rerank=False, iterations=1, batch_size=2, eval_every=1, warmup=1, pretrained=None, out=tmp_path,
                      progress=False, val_fraction=0.1)
    history = torch.load(train(cfg), weights_only=True)["history"]
    assert [h["step"] for h in history] == [1] and "val" in history[0]


def diverging_init(tmp_path):
    """Finite weights whose regression head overflows: the first loss is inf."""
    model = FCGN("mobilenet_v2")
    torch.nn.init.constant_(model.reg_head.weight, 1e38)
    torch.save(checkpoint_dict(model, AnchorConfig()), tmp_path / "huge.pt")
    return {"init": tmp_path / "huge.pt"}


@pytest.mark.parametrize("diverge, why", [
    (diverging_init, r"the loss is (inf|nan), not finite"),
    # step 1's loss is finite, its update makes the weights inf before best.pt is saved
    (lambda tmp_path: {"optimizer": "sgd", "lr": 1e38}, r"\d+ weight tensors are not finite"),
])
def test_divergence_stops_training_and_keeps_the_checkpoints(diverge, why, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name in ("best.pt", "last.pt"):  # an earlier run's good checkpoints
        (out / name).write_bytes(b"good")
    cfg = TrainConfig(rerank=False, iterations=3, batch_size=2, eval_every=1, warmup=1, pretrained=None, out=out,
                      progress=False, val_fraction=0.1, **diverge(tmp_path))
    with pytest.raises(ValueError, match=f"^training diverged at step 1: {why}"):
        train(cfg)
    assert (out / "best.pt").read_bytes() == b"good" and (out / "last.pt").read_bytes() == b"good"


@pytest.mark.parametrize("name", ["iterations", "batch_size", "eval_every"])
def test_counts_below_one_are_refused_up_front(name, tmp_path):
    # 0 iterations saved no history (IndexError), eval_every=0 divided by zero, batch_size=0 had range() fail
    cfg = TrainConfig(rerank=False, iterations=1, batch_size=2, eval_every=1, pretrained=None, out=tmp_path, progress=False)
    setattr(cfg, name, 0)
    with pytest.raises(ValueError, match=f"^{name} must be at least 1, not 0$"):
        train(cfg)
    assert not (tmp_path / "last.pt").exists()


def test_a_labels_directory_that_does_not_exist_is_refused_up_front(tmp_path):
    # a mistyped --labels trained silently on the dataset's own labels, minutes later
    cfg = TrainConfig(rerank=False, iterations=1, batch_size=2, eval_every=1, pretrained=None, out=tmp_path / "run",
                      progress=False, labels=tmp_path / "nowhere")
    with pytest.raises(ValueError, match="^--labels .*nowhere: no such directory"):
        train(cfg)
    assert not (tmp_path / "run").exists()


def test_a_fine_tune_lists_the_images_its_init_trained_on_too(tmp_path):
    # it listed only its own: eval and cv took its init's training images for unseen ones
    cfg = TrainConfig(rerank=False, iterations=1, batch_size=2, eval_every=1, warmup=1, pretrained=None, val_fraction=0,
                      split="image", progress=False)
    train(replace(cfg, fold=0, out=tmp_path / "a"))  # trains on folds 1-4
    train(replace(cfg, fold=1, out=tmp_path / "b", init=tmp_path / "a" / "last.pt"))  # on folds 0, 2-4
    data = open_cornell(DEMO_ROOT)
    hashes = lambda ids: {image_hash(data.load_image(i)) for i in ids}  # noqa: E731
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["trained_on"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["trained_on"]
    assert set(a) == hashes(split_ids(replace(cfg, fold=0), IDS)[0]) and len(a) == 24
    assert set(b) == hashes(IDS) and b == sorted(b)  # fold 1's images through a, fold 0's through b


@pytest.mark.parametrize("decay", [0.0, 1.0])
def test_the_weight_average_is_the_last_weights_at_decay_0_and_the_first_step_at_1(tmp_path, decay):
    # decay 0 averages nothing away: the last weights; decay 1 keeps its first update, a copy of
    # the weights after step 1 (torch's EMA starts from a copy). ema must be > 0 to be on, so
    # decay 0 is tested as 1e-12.
    cfg = TrainConfig(rerank=False, iterations=3, batch_size=2, eval_every=3, warmup=1, pretrained=None, out=tmp_path / "run",
                      progress=False, val_fraction=0.1, ema=decay or 1e-12)
    train(cfg)
    ema = torch.load(tmp_path / "run" / "ema.pt", weights_only=True)["state_dict"]
    if decay == 0:
        expected = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["state_dict"]
    else:
        first = TrainConfig(**{**cfg.__dict__, "iterations": 1, "eval_every": 1, "ema": 0.0, "out": tmp_path / "one"})
        first.warmup, first.schedule = 1, cfg.schedule
        train(first)
        expected = torch.load(tmp_path / "one" / "last.pt", weights_only=True)["state_dict"]
    for name, value in expected.items():
        if value.is_floating_point():
            torch.testing.assert_close(ema[name], value, rtol=1e-5, atol=1e-6, msg=name)
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert "ema" in last and last["history"][-1]["val_ema"] == pytest.approx(
        torch.load(tmp_path / "run" / "ema.pt", weights_only=True)["metrics"]["val_top1"])


def test_training_fits_the_reranker_and_verifier_on_its_full_images_into_every_checkpoint(tmp_path, capsys):
    # from the shipped weights at lr ~0: candidates that pass the metric, so the fit has both labels
    cfg = TrainConfig(iterations=2, batch_size=2, eval_every=2, warmup=1, init=DEFAULT_CHECKPOINT, lr=1e-12,
                      out=tmp_path / "run", progress=False, val_fraction=0.3, ema=0.5)
    kept = train(cfg)
    assert ("re-ranker and verifier fitted on the 20 full training images into best.pt, last.pt, ema.pt"
            in capsys.readouterr().out)
    items = cornell_items(open_cornell(DEMO_ROOT), Detector.load(kept).meta["ids"]["train"])
    files = {name: torch.load(tmp_path / "run" / name, weights_only=True) for name in ("best.pt", "last.pt", "ema.pt")}
    for name in files:
        # the re-ranker's fit on the model's own candidates of its training images, as fit_on makes it
        network = Detector.load(tmp_path / "run" / name, rerank=False)
        assert files[name]["reranker"] == fit_on(network, items).to_json(), name
    # the verifier's (a minute of CPU each: last.pt's here; best.pt has the same weights, one fit
    # serves both; ema.pt's weights differ, and so does its verifier)
    again = verify.fit_on(Detector.load(tmp_path / "run" / "last.pt", rerank=False), items).state_dict()
    assert all(torch.equal(files["last.pt"]["verifier"][k], v) for k, v in again.items())
    assert all(torch.equal(files["best.pt"]["state_dict"][k], v) for k, v in files["last.pt"]["state_dict"].items())
    assert all(torch.equal(files["best.pt"]["verifier"][k], v) for k, v in again.items())
    assert not all(torch.equal(files["ema.pt"]["verifier"][k], v) for k, v in again.items())
    assert not {"reranker", "verifier"} & Detector.load(kept).meta.keys()  # read into the Detector, not metadata
    # killed while it fitted: the next call of the same run fits what is missing, and only that
    fitted = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    torch.save({k: v for k, v in fitted.items() if k != "reranker"}, tmp_path / "run" / "last.pt")
    assert train_or_resume(cfg) == kept
    assert ("kept, not retrained\nre-ranker and verifier fitted on the 20 full training images into last.pt\n"
            in capsys.readouterr().out)
    refitted = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert refitted["reranker"] == fitted["reranker"]
    assert all(torch.equal(refitted["verifier"][k], v) for k, v in fitted["verifier"].items())
    train(replace(cfg, out=tmp_path / "plain", rerank=False, ema=0.0))
    for name in ("best.pt", "last.pt"):
        plain = Detector.load(tmp_path / "plain" / name)
        assert plain.reranker is None and plain.verifier is None


def test_the_ignore_band_is_wired_into_training(tmp_path):
    counts = {}
    for on in (False, True):
        cfg = TrainConfig(rerank=False, iterations=3, batch_size=4, eval_every=3, warmup=1, pretrained=None, out=tmp_path / str(on),
                          progress=False, val_fraction=0, ignore_correct=on)
        train(cfg)
        history = torch.load(tmp_path / str(on) / "last.pt", weights_only=True)["history"]
        counts[on] = sum(h["ignored"] for h in history)
    # untrained heads decode to the anchors themselves, and some anchors already pass the metric
    assert counts[False] == 0 and counts[True] > 0


def test_the_ranking_term_is_wired_into_training(tmp_path):
    from grasp_viz.cli import main

    histories = {}
    for weight in ("0", "2.5"):
        assert main(["train", "--no-rerank", "--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--no-pretrained",
                     "--val-fraction", "0", "--no-progress", "--rank-loss", weight,
                     "--out", str(tmp_path / weight)]) == 0
        last = torch.load(tmp_path / weight / "last.pt", weights_only=True)
        assert last["config"]["rank_loss"] == float(weight)
        histories[weight] = last["history"]
    # step 1 starts from the same weights and batch: the term alone tells the two losses apart
    first, ranked = histories["0"][0], histories["2.5"][0]
    assert first["rank"] == 0 and ranked["rank"] > 0 and ranked["cls"] == pytest.approx(first["cls"])
    assert ranked["loss"] == pytest.approx(first["loss"] + 2.5 * ranked["rank"])


def test_the_quality_target_is_wired_into_training(tmp_path):
    from grasp_viz.cli import main

    histories = {}
    for name, flag in (("paper", []), ("quality", ["--quality-target"])):
        assert main(["train", "--no-rerank", "--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--no-pretrained",
                     "--val-fraction", "0", "--no-progress", *flag, "--out", str(tmp_path / name)]) == 0
        last = torch.load(tmp_path / name / "last.pt", weights_only=True)
        assert last["config"]["quality_target"] is (name == "quality")
        histories[name] = last["history"]
    # step 1 starts from the same weights and batch: untrained heads decode to the anchors, whose
    # Jaccard with their GTs is under 1, so only the positives' class targets differ
    paper, quality = histories["paper"][0], histories["quality"][0]
    assert quality["reg"] == pytest.approx(paper["reg"]) and quality["cls"] != pytest.approx(paper["cls"])


# 15 deg = 90/k: every GT but one exactly at an anchor's angle gets a second anchor (at most 1
# more); 16 px = half a cell: every centre inside the grid's edge gets 1 to 3 more.
@pytest.mark.parametrize("option, near, most", [("border_positives", 15, 2), ("cell_positives", 16, 4)])
def test_extra_positives_are_wired_into_training(option, near, most, tmp_path):
    from grasp_viz.cli import main

    counts = {}
    for value in (0, near):
        assert main(["train", "--no-rerank", "--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--no-pretrained",
                     "--val-fraction", "0", "--no-progress", "--" + option.replace("_", "-"), str(value),
                     "--out", str(tmp_path / str(value))]) == 0
        last = torch.load(tmp_path / str(value) / "last.pt", weights_only=True)
        assert last["config"][option] == value
        counts[value] = sum(h["positives"] for h in last["history"])
    # the same batches (same seed): more positives, at most `most` times as many
    assert counts[0] < counts[near] <= most * counts[0]


def test_frozen_batch_norms_keep_their_start_through_training_and_validation(tmp_path):
    from grasp_viz.cli import main

    # Without ImageNet weights a batch norm starts as the identity: mean 0, variance 1, scale 1,
    # shift 0. Validating after each step puts the model through eval and back twice.
    for frozen in (False, True):
        out = tmp_path / str(frozen)
        assert main(["train", "--no-rerank", "--iterations", "3", "--batch-size", "2", "--eval-every", "1", "--no-pretrained",
                     "--val-fraction", "0.2", "--no-progress", "--out", str(out)] + ["--freeze-bn"] * frozen) == 0
        last = torch.load(out / "last.pt", weights_only=True)
        assert last["config"]["freeze_bn"] is frozen and len(last["history"]) == 3
        state = last["state_dict"]
        norms = [name[:-len(".running_mean")] for name in state if name.endswith(".running_mean")]
        assert len(norms) == 52  # MobileNetV2's
        start = {"running_mean": 0.0, "running_var": 1.0, "weight": 1.0, "bias": 0.0, "num_batches_tracked": 0}
        kept = all(torch.all(state[f"{n}.{key}"] == value) for n in norms for key, value in start.items())
        assert kept is frozen
        torch.manual_seed(0)  # train's seed, before the model is made: its start
        for name, value in FCGN().state_dict().items():  # the rest trained
            assert torch.equal(state[name], value) is (kept and name.rsplit(".", 1)[0] in norms), name


def test_batches_take_the_chosen_share_of_full_images():
    from grasp_viz.train import batches

    class Numbers:  # item i is the image "i"
        def __len__(self):
            return 10

        def __getitem__(self, i):
            return torch.tensor([float(i)]), torch.zeros((0, 5))

    stream = batches(Numbers(), 4, seed=0, full=3, full_share=0.5)
    seen = [next(stream)[0].flatten().tolist() for _ in range(30)]
    assert all(sum(v < 3 for v in batch) == 2 for batch in seen)  # 2 of 4 from the 3 full images
    assert {v for batch in seen for v in batch} == set(range(10))  # every image of both pools comes up
    with pytest.raises(ValueError, match="images on both sides"):
        train(TrainConfig(rerank=False, iterations=1, batch_size=2, pretrained=None, progress=False, full_share=0.5))


def test_two_processes_train_in_step_and_rank_0_writes_the_checkpoint(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "ddp"
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "grasp_viz.cli",
                          "train", "--no-rerank", "--iterations", "3", "--batch-size", "2", "--eval-every", "3", "--no-pretrained",
                          "--threads", "1", "--no-progress", "--val-fraction", "0", "--out", str(out),
                          "--log-file", str(tmp_path / "log.jsonl")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "weights identical on 2 processes" in run.stdout  # checked at the end of training, on all ranks
    assert run.stdout.count("checkpoint: ") == 1
    checkpoint = torch.load(out / "last.pt", weights_only=True)
    assert [h["step"] for h in checkpoint["history"]] == [1, 2, 3]
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == 3  # one writer
    assert Detector.load(out / "last.pt").model.backbone_name == "mobilenet_v2"


def test_the_regression_form_is_wired_into_training(tmp_path):
    from grasp_viz.cli import main

    histories = {}
    for name, flags in (("paper", []), ("code", ["--reg-weight", "2", "--target-std", "0.1", "0.1", "0.2", "0.2", "0.1"])):
        assert main(["train", "--no-rerank", "--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--no-pretrained",
                     "--val-fraction", "0", "--no-progress", *flags, "--out", str(tmp_path / name)]) == 0
        last = torch.load(tmp_path / name / "last.pt", weights_only=True)
        histories[name] = last["history"]
    assert last["config"]["reg_weight"] == 2.0 and last["config"]["target_std"] == [0.1, 0.1, 0.2, 0.2, 0.1]
    # step 1: the same weights and batch; untrained heads regress nothing, so every residual is
    # its target, and dividing by 0.1-0.2 makes the term larger, the classification the same
    paper, code = histories["paper"][0], histories["code"][0]
    assert code["cls"] == pytest.approx(paper["cls"]) and code["reg"] > 2 * paper["reg"]
    assert code["loss"] == pytest.approx(code["cls"] + 2 * code["reg"])
    with pytest.raises(ValueError, match="--target-std 5 positive numbers"):
        train(TrainConfig(rerank=False, iterations=1, pretrained=None, target_std=(0.1, 0.1, 0.2, 0.2, 0.0), out=tmp_path / "bad"))


def test_nearby_targets_are_wired_into_training(tmp_path):
    from grasp_viz.cli import main

    histories = {}
    for name, flags in (("paper", []), ("nearby", ["--nearby-radius", "32"])):
        assert main(["train", "--no-rerank", "--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--no-pretrained",
                     "--val-fraction", "0", "--no-progress", *flags, "--out", str(tmp_path / name)]) == 0
        last = torch.load(tmp_path / name / "last.pt", weights_only=True)
        histories[name] = last["history"]
    assert last["config"]["nearby_radius"] == 32.0
    # step 1: the same weights and batch. The demo labels lie 14 px apart along their parts, so
    # some positives have another GT of their bin within 32 px: the minimum over them is lower.
    paper, nearby = histories["paper"][0], histories["nearby"][0]
    assert nearby["cls"] == pytest.approx(paper["cls"]) and nearby["reg"] < 0.99 * paper["reg"]
    with pytest.raises(ValueError, match="--nearby-radius must be 0 or more px"):
        train(TrainConfig(rerank=False, iterations=1, pretrained=None, nearby_radius=-1.0, out=tmp_path / "bad"))


def test_output_stride_16_trains_loads_and_fine_tunes_from_stride_32(tmp_path):
    from grasp_viz.cli import main

    common = ["--iterations", "2", "--batch-size", "2", "--eval-every", "2", "--val-fraction", "0", "--no-progress",
              "--no-rerank"]
    assert main(["train", "--no-rerank", *common, "--no-pretrained", "--out", str(tmp_path / "coarse")]) == 0
    # the same weights' shapes: a stride-32 run starts a stride-16 one (the recipe's second phase)
    assert main(["train", "--no-rerank", *common, "--output-stride", "16", "--init", str(tmp_path / "coarse" / "last.pt"),
                 "--out", str(tmp_path / "fine")]) == 0
    detector = Detector.load(tmp_path / "fine" / "last.pt")
    assert detector.anchors.stride == detector.model.stride == 16
    prediction = detector.predict(np.zeros((480, 640, 3), np.uint8))
    assert prediction.grid == (20, 20) and prediction.grasps.shape == (2400, 5)
    # anchor centres 16 px apart in the input, (i + 1/2) * 16: 8, 24, ... 312
    assert sorted(set(detector.anchors.anchors((20, 20))[:, 0].tolist()))[:3] == [8.0, 24.0, 40.0]
    coarse = Detector.load(tmp_path / "coarse" / "last.pt")
    assert coarse.anchors.stride == 32 and coarse.predict(np.zeros((480, 640, 3), np.uint8)).grid == (10, 10)


def test_images_without_labels_get_a_reranker_and_no_verifier_not_a_crash(tmp_path):
    # e.g. a labels directory where every training image's grasps were deleted: nothing to jitter
    torch.manual_seed(0)
    model = FCGN("mobilenet_v2").eval()
    torch.save(checkpoint_dict(model, AnchorConfig()), tmp_path / "last.pt")
    image = open_cornell(DEMO_ROOT).load_image("pcd0000")
    items = [Item("a", image, np.zeros((0, 5))), Item("b", image, np.zeros((0, 5)))]
    add_rerankers(TrainConfig(out=tmp_path), items)
    saved = torch.load(tmp_path / "last.pt", weights_only=True)
    assert "reranker" in saved and "verifier" not in saved
    assert Detector.load(tmp_path / "last.pt").verifier is None
