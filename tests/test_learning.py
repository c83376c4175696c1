"""A real learning test: a few CPU minutes of training on the demo set detect grasps on demo
images it has never seen (new poses, positions and lighting of its objects)."""

import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items
from grasp_viz.demo import generate
from grasp_viz.detector import Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.network import FCGN, load_imagenet
from grasp_viz.train import TrainConfig, train

ITERATIONS = 200  # about 130 s at 13 images/s on 2 cores


def test_training_on_the_demo_set_detects_grasps_on_unseen_images(tmp_path, mobilenet_weights):
    generate(tmp_path / "unseen", seed=1, n_images=12)  # the same objects, new scenes
    unseen = open_cornell(tmp_path / "unseen")
    items = cornell_items(unseen, unseen.ids)

    torch.manual_seed(0)
    untrained = FCGN()
    load_imagenet(untrained, mobilenet_weights)
    before = evaluate_items(Detector(untrained.eval(), AnchorConfig(), {}), items).accuracy

    cfg = TrainConfig(rerank=False, iterations=ITERATIONS, batch_size=8, val_fraction=0, schedule="cosine",
                      pretrained=mobilenet_weights, out=tmp_path / "run", progress=False, eval_every=ITERATIONS)
    after = evaluate_items(Detector.load(train(cfg)), items)
    print(f"top-1 on 12 unseen demo images: untrained {before:.2f}, trained {after.accuracy:.2f}")
    assert before <= 0.25
    assert after.accuracy >= 0.8, after.report()
