import time

import numpy as np
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items, image_hash
from grasp_viz.detector import Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.labels import LabelStore
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.retrain import Retrainer, before_after, failure


def test_failure_names_the_signal_and_the_error_line_not_progress_text():
    assert failure(-9, []) == ("training killed by SIGKILL (e.g. out of memory, or kill -9) (it printed nothing); "
                               "the model is unchanged")
    said = ["some warning", "grasp-viz train: error: /x/bad.pt is not a grasp-viz checkpoint: EOF", ""]
    assert failure(2, said) == ("training exit code 2: grasp-viz train: error: /x/bad.pt is not a grasp-viz "
                                "checkpoint: EOF; the model is unchanged")
    assert "warning / boom" in failure(1, ["warning", "boom"])  # no 'error' line: the last lines as they are


def test_a_failed_retrain_reports_the_childs_own_error(tmp_path):
    store = LabelStore(tmp_path / "labels", open_cornell(DEMO_ROOT))
    retrainer = Retrainer(DEMO_ROOT, store, iterations=2)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"")  # e.g. a checkpoint truncated by a full disk
    retrainer.start(bad)
    end = time.monotonic() + 120
    while retrainer.poll().state == "running" and time.monotonic() < end:
        time.sleep(0.2)
    status = retrainer.status
    assert status.state == "failed" and status.message.startswith("training exit code 2: grasp-viz train: error: ")
    assert str(bad) in status.message and "Traceback" not in status.message
    assert (retrainer.out / "stderr.txt").read_text().strip().endswith(status.message.split(": ", 1)[1].split(";")[0])


def test_before_after_scores_held_out_images_and_lists_what_changed(tmp_path):
    store = LabelStore(tmp_path, open_cornell(DEMO_ROOT))
    torch.manual_seed(0)
    copy = store.dataset.load_image("pcd0003")  # the model before was trained on this image, by its pixels
    old = Detector(FCGN().eval(), AnchorConfig(), {"trained_on": [image_hash(copy)]})
    torch.manual_seed(3)
    new = Detector(FCGN().eval(), AnchorConfig(), {})
    ids = ["pcd0003", "pcd0004", "pcd0005", "pcd0006"]
    store.remove("pcd0004", store.labels("pcd0004")[0])
    c = before_after(old, new, store, ids, "object")
    items = cornell_items(store.dataset, ids)
    np.testing.assert_array_equal(c.correct["after / original"], evaluate_items(new, items).correct())
    np.testing.assert_array_equal(c.correct["before / corrected"],
                                  evaluate_items(old, cornell_items(store.dataset, ids, store)).correct())
    b, a = c.correct["before / corrected"], c.correct["after / corrected"]
    assert c.fixed() == [i for i, x, y in zip(ids, b, a) if y and not x]
    assert c.broken() == [i for i, x, y in zip(ids, b, a) if x and not y]
    assert c.seen_before == 1 and "on 4 held-out images (object-wise" in c.text()
    assert "trained on 1 of them" in c.text()
