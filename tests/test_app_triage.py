"""Failure triage in the tool (issue 15): the gallery, two models side by side, the causes."""

import json
import time

from apptools import RawTab, running, untrained_detector, wait_for

from grasp_viz.cornell import open_cornell
from grasp_viz.gallery import GAP, TILE
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.predictions import load_predictions
from grasp_viz.session import Session, open_entries, second_model


def click(client, tab, name, pixel):
    """What the viewer sends for a click on scene node ``name`` at image pixel ``pixel``: a ray
    straight down onto it."""
    client.send({"type": "SceneNodeClickMessage", "name": name, "instance_index": None,
                 "ray_origin": [float(pixel[0]), float(pixel[1]), -1200.0], "ray_direction": [0.0, 0.0, 1.0],
                 "screen_pos": [0.5, 0.5], "modifier": None, "owner": str(tab.client.client_id)})


def predictions_file(path, ids, score):
    """Another detector's predictions: the first GT of each image, with score ``score(i)``."""
    data = open_cornell(DEMO_ROOT)
    path.write_text(json.dumps({"images": [
        {"image": data[id].image_path.name,
         "grasps": [dict(zip(("x", "y", "w", "h", "theta", "score"), [*map(float, data[id].pos[0]), score(i)]))]}
        for i, id in enumerate(ids)]}))
    return path


def test_the_gallery_pages_sorts_and_a_click_on_a_thumbnail_opens_it(tmp_path):
    ids = open_cornell(DEMO_ROOT).ids
    file = predictions_file(tmp_path / "p.json", ids, lambda i: 0.9 - 0.02 * i)  # later images score lower
    session = Session(open_entries(DEMO_ROOT), untrained_detector(), model="predictions p.json",
                      predictions=load_predictions(file))
    with running(session, score=True) as app:
        client = RawTab(app).open()
        wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
        (tab,) = app.tabs.values()
        client.set(tab.handles["gallery"], True)
        wait_for(lambda: tab.gallery == ids[:12], what="the first page, by id")
        assert tab.shown is None and "Page **1 / 3**: 30 images under 'all'" in tab.handles["gallery_page"].content
        app.gallery.turn(tab.client.client_id, 1)
        wait_for(lambda: tab.gallery == ids[12:24], what="the second page")
        th, tw = TILE
        click(client, tab, "/gallery", (GAP + 1 * (tw + GAP) + tw / 2, GAP + 1 * (th + GAP) + th / 2))  # tile 5
        wait_for(lambda: tab.shown and tab.shown[0] == ids[12 + 5], what="the clicked image opened")
        assert not tab.view.gallery and tab.handles["gallery"].value is False
        # sorted by score, lowest first, once every image is scored: the last ids first
        wait_for(lambda: len(app.session.results()) == 30, timeout=120, what="every image scored")
        tab.view.gallery, tab.view.gallery_sort, tab.view.gallery_page = True, "score (lowest first)", 0
        app.mark(tab.client.client_id)
        wait_for(lambda: tab.gallery == ids[::-1][:12], what="the page sorted by score")
        click(client, tab, "/gallery", (GAP - 3, GAP - 3))  # on the gap: nothing opens
        time.sleep(0.5)
        assert tab.view.gallery
        click(client, tab, "/gallery", (GAP + 5, GAP + 5))
        wait_for(lambda: tab.shown and tab.shown[0] == ids[-1], what="the lowest score opened")
        client.close()


def test_two_models_side_by_side_fixed_broken_and_the_paired_tables(tmp_path):
    # B: the first GT of each of the first 20 images, as another detector's predictions: right
    # on exactly those 20 (Jaccard 1, 0 deg), wrong on the 10 it has nothing for.
    ids = open_cornell(DEMO_ROOT).ids
    right = ids[:20]
    predictions_file(tmp_path / "b.json", right, lambda i: 0.9)
    a = Session(open_entries(DEMO_ROOT), untrained_detector())
    b = second_model(a, tmp_path / "b.json")
    assert b.model == "predictions b.json"
    with running(a, score=True, compare=b) as app:
        client = RawTab(app).open()
        wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
        (tab,) = app.tabs.values()
        wait_for(lambda: len(a.results()) == 30 and sum(b.predicted(i) for i in ids) == 30, timeout=120,
                 what="both models scored")
        results_a, results_b = a.results(), b.results()
        assert [i for i in ids if results_b[i].correct()] == right  # the known answer
        a_right = {i for i in ids if results_a[i].correct()}
        for name, expected in (("fixed by B", [i for i in right if i not in a_right]),
                               ("broken by B", [i for i in ids[20:] if i in a_right]),
                               ("both wrong", [i for i in ids[20:] if i not in a_right])):
            tab.handles["filter"].value = name
            wait_for(lambda: app.shown_ids(tab.view) == expected, what=name)
            if expected:
                wait_for(lambda: tab.shown and tab.shown[0] == expected[0], what=f"the first of '{name}'")
        assert "fixed by B" in tab.handles["filter"].options
        tab.handles["filter"].value = "fixed by B"
        wait_for(lambda: tab.shown and tab.shown[0] == right[0] or right[0] in a_right, what="a fixed image")
        # B's top-1 is drawn over A's, in B's style, and the folder has both tables
        wait_for(lambda: "paired on 30 images" in tab.handles["compare"].content, what="the comparison")
        text = tab.handles["compare"].content
        assert f"B **{100 * 20 / 30:.1f} %**" in text and f"fixed by B {20 - len(a_right & set(right))}" in text
        assert tab.overlays.sent["/overlay/top1_b_ok"][0] is True  # visible on a fixed image
        assert "B **predictions b.json**: scored 30 / 30" in tab.handles["position"].content
        client.close()
