"""The browser tool end to end: a real ViserServer on a free port, a real headless Chromium.

Chromium is Debian's (``apt-get install chromium``), driven by Playwright with
``executable_path``; never ``playwright install``. CI installs it; elsewhere the tests skip
without it.
"""

import io
import re
import shutil
import threading
import time

import numpy as np
import pytest
import torch
from PIL import Image

from grasp_viz.anchors import AnchorConfig
from grasp_viz.app.teach import TeachPanel
from grasp_viz.detector import Detector
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.session import Session, open_entries
from grasp_viz.view import handle_points, hits, shown_predictions

from apptools import RawTab, browser_page, raw_tabs, running, untrained_detector, wait_for


@pytest.fixture(scope="module")
def app():
    with running(Session(open_entries(DEMO_ROOT), untrained_detector())) as app:
        yield app


@pytest.fixture(scope="module")
def page(browser, app):
    with browser_page(browser, app) as page:
        yield page


def tab_of(app):
    (tab,) = app.tabs.values()
    return tab


def canvas_pixels(page) -> np.ndarray:
    box = page.locator("canvas").first.bounding_box()
    shot = page.screenshot(clip={"x": box["x"] + 320, "y": box["y"] + 160,
                                 "width": box["width"] - 340, "height": box["height"] - 200})
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(float)


def screen_of(page, tab, pixel):
    """Where an image pixel is on screen: the camera looks at the image centre from 1200 px
    with tan(fov / 2) = 0.575 H / 1200, so one pixel is canvas_h / (1.15 H) screen px."""
    box = page.locator("canvas").first.bounding_box()
    h, w = tab.size
    s = box["height"] / (1.15 * h)
    return (box["x"] + box["width"] / 2 + (pixel[0] - w / 2) * s,
            box["y"] + box["height"] / 2 + (pixel[1] - h / 2) * s)


def test_browser_renders_steps_filters_and_selects(app, page):
    tab = tab_of(app)
    assert tab.shown[0] == "pcd0000"
    wait_for(lambda: "1 / 30" in page.inner_text("body"), what="the first position text")
    time.sleep(3)  # software GL fades the first frame in
    first = canvas_pixels(page)
    assert first.std() > 5, "the canvas is blank"

    # the next-image hotkey (N) changes the image
    page.mouse.click(5, 5)
    page.keyboard.press("n")
    wait_for(lambda: tab.shown and tab.shown[0] == "pcd0001", what="hotkey N")
    wait_for(lambda: "2 / 30" in page.inner_text("body"), what="the position text")
    time.sleep(2)
    assert np.abs(canvas_pixels(page) - first).mean() > 1, "the image did not change"

    # the score slider changes what is drawn
    before = len(tab.drawn.get("pred", ((), ()))[1])
    assert before > 0
    box = page.locator('input[type="text"][value="0.3"]').element_handle()
    box.fill("0.99")
    box.press("Enter")
    wait_for(lambda: tab.view.score_threshold == pytest.approx(0.99), what="the slider")
    wait_for(lambda: len(tab.drawn.get("pred", ((), ()))[1]) < before, what="fewer predictions drawn")

    # a click on a rectangle shows its details
    entry = app.session.entries[app.session.index_of["pcd0001"]]
    target = entry.pos[0, :2]
    expected = hits(target, tab.drawn)[0]
    page.mouse.click(*screen_of(page, tab, target))
    wait_for(lambda: tab.view.selected == expected, what="the selection")
    word = "Selected: GT positive" if expected[0] == "gt_pos" else "Selected: prediction"
    wait_for(lambda: word in page.inner_text("body"), what="the details")


def test_handlers_drive_the_view(app, page):
    tab = tab_of(app)
    cid = tab.client.client_id
    app.browse.jump(cid, "pcd0005")
    wait_for(lambda: tab.shown and tab.shown[0] == "pcd0005", what="jump")
    app.browse.step(cid, -1)
    wait_for(lambda: tab.shown and tab.shown[0] == "pcd0004", what="step back")
    tab.view.score_threshold, tab.view.top_k = 0.0, 25
    app.mark(cid)
    s = app.session.scored("pcd0004")
    wait_for(lambda: "pred" in tab.drawn and tab.drawn["pred"][1].tolist() == shown_predictions(s, tab.view).tolist(),
             what="25 predictions drawn")
    assert len(tab.drawn["pred"][1]) == 25
    top = s.prediction.grasps[s.order[0]]
    app.selection.click(cid, top[:2])
    wait_for(lambda: tab.view.selected is not None, what="a selection")
    assert tab.view.selected == hits(top[:2], tab.drawn)[0]
    # the inference of an image is cached per model version: no second run
    assert app.session.scored("pcd0004") is s


def test_serve_reports_the_port_it_really_took_and_stops(capsys, tmp_path):
    import socket

    from grasp_viz.app import serve
    from grasp_viz.detector import checkpoint_dict

    checkpoint = tmp_path / "model.pt"
    torch.save(checkpoint_dict(FCGN(), AnchorConfig()), checkpoint)
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))  # hold a port, as another program would
    busy.listen()
    port = busy.getsockname()[1]
    ready, stop = threading.Event(), threading.Event()
    thread = threading.Thread(target=serve, args=(DEMO_ROOT / "pcd0003r.png", checkpoint),
                              kwargs={"port": port, "ready": ready, "stop": stop, "compare": checkpoint,
                                      "cache": tmp_path / "cache"})
    thread.start()
    assert ready.wait(60)
    # the background scorer caches the image's prediction on disk: a reopen runs no network
    wait_for(lambda: len(list((tmp_path / "cache").rglob("*.npz"))) == 1, what="the prediction cached")
    out = capsys.readouterr().out
    assert "comparing with model.pt (B)" in out
    assert f"port {port} is busy: viser moved to " in out
    moved = int(out.split("viser moved to ")[1].split()[0])
    assert f"serving 1 images from {DEMO_ROOT / 'pcd0003r.png'} at http://127.0.0.1:{moved}" in out
    stop.set()
    thread.join(30)
    busy.close()
    assert not thread.is_alive() and "grasp-viz stopped" in capsys.readouterr().out


@pytest.mark.parametrize("flags", [[], ["--no-rerank"]])
def test_serve_applies_the_checkpoints_reranker_to_a_and_b_unless_told_not_to(flags, capsys, tmp_path, monkeypatch):
    import grasp_viz.app
    from grasp_viz.cli import main
    from grasp_viz.detector import checkpoint_dict
    from grasp_viz.rerank import FEATURES, Reranker

    checkpoint = tmp_path / "model.pt"
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("log_w")] = -1.0  # the narrowest of the 10 best first: not the score's order
    reranker = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights).to_json()
    torch.manual_seed(0)
    model = FCGN()
    torch.nn.init.normal_(model.reg_head.bias, std=0.3)  # each of the k anchors its own width
    torch.save(checkpoint_dict(model, AnchorConfig(), reranker=reranker), checkpoint)
    apps, ready, stop = [], threading.Event(), threading.Event()
    real_app, real_serve = grasp_viz.app.App, grasp_viz.app.serve
    monkeypatch.setattr(grasp_viz.app, "App", lambda *a, **kw: apps.append(real_app(*a, **kw)) or apps[-1])
    monkeypatch.setattr(grasp_viz.app, "serve", lambda *a, **kw: real_serve(*a, ready=ready, stop=stop, **kw))
    image = DEMO_ROOT / "pcd0003r.png"
    thread = threading.Thread(target=main, args=(["serve", "--dataset", str(image), "--checkpoint", str(checkpoint),
                                                  "--compare", str(checkpoint), "--port", "0",
                                                  "--cache", str(tmp_path / "cache"), *flags],))
    thread.start()
    try:
        assert ready.wait(60)
        (app,) = apps
        ranked = not flags
        assert (app.session.detector.reranker is not None, app.compare.detector.reranker is not None) == (ranked,) * 2
        out = capsys.readouterr().out
        assert (f"{checkpoint}: its re-ranker orders each image's 10 best" in out) == ranked
        assert "busy" not in out  # --port 0: any free port, none was busy
        # what the tool shows, A and B: the re-ranker's order of the 10 best first, or the score's
        for session in (app.session, app.compare):
            scored = session.scored(session.entries[0].id)
            assert (scored.prediction.ranked is not None) == ranked
            by_score = scored.prediction.score_order()[:10]
            expected = scored.prediction.ranked if ranked else by_score
            assert scored.order[:10].tolist() == expected.tolist() and sorted(expected) == sorted(by_score)
            assert (expected.tolist() != by_score.tolist()) == ranked
    finally:
        stop.set()
        thread.join(30)
    assert not thread.is_alive()


def test_teaching_mode_walkthrough_and_numbers(app, page):
    from grasp_viz.augment import warp_grasps
    from grasp_viz.detector import input_transform
    from grasp_viz.teach import WALKTHROUGH, explain_gt

    tab = tab_of(app)
    cid = tab.client.client_id
    app.browse.jump(cid, "pcd0002")
    wait_for(lambda: tab.shown and tab.shown[0] == "pcd0002", what="jump")
    page.get_by_text("Teach", exact=True).first.click()
    wait_for(lambda: WALKTHROUGH[0][0] in page.inner_text("body"), what="the walkthrough")
    for _ in range(len(WALKTHROUGH) + 1):  # one click past the end stays on the last page
        page.get_by_text("Next ▶").first.click()
    wait_for(lambda: tab.view.step == len(WALKTHROUGH) - 1, what="the last page")
    wait_for(lambda: WALKTHROUGH[-1][0] in page.inner_text("body"), what="the last page's text")
    page.get_by_text("◀ Back").first.click()
    wait_for(lambda: tab.view.step == len(WALKTHROUGH) - 2, what="back one page")

    # the numbers shown are the library's: explain GT 1 of pcd0002 in the network input
    tab.view.teach, tab.view.teach_gt = True, 1
    app.mark(cid)
    entry = app.session.entries[app.session.index_of["pcd0002"]]
    image = app.session.image("pcd0002")
    gt = warp_grasps(entry.pos, input_transform(image.shape[:2]))[1]
    expected = explain_gt(gt, (10, 10), app.session.detector.anchors)
    wait_for(lambda: expected.text in tab.handles["teach_text"].content, what="the explanation")
    assert "tθ = " in tab.handles["teach_text"].content and "Hard negatives" in tab.handles["teach_text"].content
    # clicking a GT picks it for the teaching panel
    tab.view.layers = {"gt_pos"}
    app.mark(cid)
    wait_for(lambda: "gt_pos" in tab.drawn and "pred" not in tab.drawn, what="GTs only")
    app.selection.click(cid, entry.pos[2, :2])
    wait_for(lambda: tab.view.selected is not None, what="a GT selected")
    assert tab.view.selected[0] == "gt_pos" and tab.view.selected[1] == f"o{tab.view.teach_gt}"


def test_labelling_draw_undo_redo_accept_delete_and_conflicts(tmp_path, browser):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.geometry import grasp_from_opening
    from grasp_viz.labels import LabelStore

    dataset = open_cornell(DEMO_ROOT)
    store = LabelStore(tmp_path / "labels", dataset)
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store)) as app, browser_page(browser, app) as page:
        tab = tab_of(app)
        cid = tab.client.client_id
        n = len(dataset["pcd0000"].pos)
        assert tab.view.jaw == round(np.median(dataset["pcd0000"].pos[:, 3]))  # the default jaw size

        # draw a grasp by dragging in the browser, from jaw to jaw
        tab.view.mode = "draw"
        p0, p1 = np.array([250.0, 300]), np.array([300.0, 260])
        page.mouse.move(*screen_of(page, tab, p0))
        page.mouse.down()
        page.mouse.move(*screen_of(page, tab, p1), steps=10)
        page.mouse.up()
        wait_for(lambda: len(store.labels("pcd0000")) == n + 1, what="the drawn grasp on disk")
        drawn = store.labels("pcd0000")[-1]
        expected = grasp_from_opening(p0, p1, tab.view.jaw)
        assert drawn.source == "added" and np.abs(drawn.grasp[:4] - expected[:4]).max() < 3
        exported = open_cornell(store.export_cornell(tmp_path / "export"))  # Cornell format, readable
        np.testing.assert_allclose(exported["pcd0000"].pos[-1], drawn.grasp, atol=1e-3)

        # undo (Ctrl+Z in the browser) and redo
        wait_for(lambda: tab.revision == 1, what="the redraw")
        page.keyboard.press("Control+z")
        wait_for(lambda: len(store.labels("pcd0000")) == n, what="undo")
        wait_for(lambda: tab.revision == 2, what="the redraw")
        app.edit.redo(cid)
        wait_for(lambda: len(store.labels("pcd0000")) == n + 1, what="redo")

        # accept a prediction: it becomes a label with its model and score
        wait_for(lambda: tab.revision == 3, what="the redraw")
        s = app.session.scored("pcd0000")
        tab.view.selected = ("pred", int(s.order[0]))
        page.keyboard.press("Enter")  # the accept hotkey
        wait_for(lambda: len(store.labels("pcd0000")) == n + 2, what="accept")
        accepted = store.labels("pcd0000")[-1]
        assert accepted.source == "accepted" and accepted.score == pytest.approx(float(s.prediction.scores[s.order[0]]))
        np.testing.assert_allclose(accepted.grasp, s.prediction.grasps[s.order[0]], atol=1e-9)

        # mark an original label wrong: it leaves the corrected set, its file stays as it was
        wait_for(lambda: tab.revision == 4, what="the redraw")
        original = dataset["pcd0000"].pos_path.read_bytes()
        tab.view.selected = ("gt_pos", "o0")
        app.edit.delete(cid)
        wait_for(lambda: len(store.labels("pcd0000")) == n + 1, what="delete")
        assert dataset["pcd0000"].pos_path.read_bytes() == original

        # another writer moved the label this tab shows: this tab's edit of it is refused, not merged blindly
        wait_for(lambda: tab.revision == 5, what="the redraw")
        accepted = store.labels("pcd0000")[-1]
        tab.view.selected = ("gt_pos", accepted.uid)
        store.replace("pcd0000", accepted, [320, 240, 30, 15, 0])  # e.g. a second tab, before this one redraws
        app.edit.delete(cid)
        assert len(store.labels("pcd0000")) == n + 1 and store.labels("pcd0000")[-1].uid == accepted.uid
        np.testing.assert_allclose(store.labels("pcd0000")[-1].grasp, [320, 240, 30, 15, 0])

        # drag a handle of a selected label: the jaw p1 moves, p0 stays
        wait_for(lambda: tab.revision == 6, what="the redraw")
        tab.view.selected = ("gt_pos", "o1")
        label = store.labels("pcd0000")[0]
        target = handle_points(label.grasp)["p1"] + [5.0, -3.0]
        app.edit.move_handle(cid, "p1", target)
        wait_for(lambda: store.read("pcd0000")["revision"] == 7, what="the handle edit")
        edited = store.labels("pcd0000")[-1]
        np.testing.assert_allclose(handle_points(edited.grasp)["p0"], handle_points(label.grasp)["p0"], atol=1e-6)
        np.testing.assert_allclose(handle_points(edited.grasp)["p1"], target, atol=1e-6)

        # the review queue: reject one (remembered, not shown again), confirm the next
        wait_for(lambda: tab.revision == 7, what="the redraw")
        app.review.next(cid)
        first = tab.reviewing
        assert first is not None
        app.review.reject(cid)
        wait_for(lambda: len(store.rejected(first[0])) == 1, what="reject")
        wait_for(lambda: tab.reviewing is not None and tab.reviewing != first, what="the next candidate")
        second = tab.reviewing
        before = len(store.labels(second[0]))
        app.review.confirm(cid)
        wait_for(lambda: len(store.labels(second[0])) == before + 1, what="confirm")
        assert store.labels(second[0])[-1].source == "accepted"

        # accept all confident unlabelled predictions of an image in one change (one undo step)
        app.browse.jump(cid, "pcd0010")
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0010", what="jump")
        tab.view.score_threshold = 0.0
        revision = store.read("pcd0010")["revision"]
        app.edit.accept_all(cid)
        wait_for(lambda: store.read("pcd0010")["revision"] == revision + 1, what="accept all")
        assert len(store.labels("pcd0010")) > len(dataset["pcd0010"].pos)


def test_retrain_from_the_browser_moves_the_progress_bar_and_changes_the_model(tmp_path, browser):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    dataset = open_cornell(DEMO_ROOT)
    store = LabelStore(tmp_path / "labels", dataset)
    store.add("pcd0000", GRASP_FOR_RETRAIN)
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store)) as app, \
            browser_page(browser, app) as page:
        app.retrain.retrainer.iterations = 6  # a short retrain
        tab = tab_of(app)
        page.get_by_text("Retrain the model", exact=True).click()  # the folder starts collapsed
        page.get_by_role("button", name="Retrain", exact=True).click()
        wait_for(lambda: app.retrain.retrainer.status.state == "running", what="the retrain to start")
        wait_for(lambda: 0 < tab.handles["progress"].value, timeout=120, what="the progress bar to move")
        wait_for(lambda: re.fullmatch(r"step [1-6] / 6 · \d+:\d\d elapsed · about \d+:\d\d left",
                                      tab.handles["steps"].content), what="step / total, elapsed and time left")
        # the watch thread sets the model, then each tab's menu, report and comparison: wait for the last
        def adopted():
            c = app.retrain.comparison
            return c is not None and tab.handles["fixed"].options == (
                "-", *(f"fixed {i}" for i in c.fixed()), *(f"broken {i}" for i in c.broken()))
        # (after the steps, the child fits the re-ranker and verifier: a minute here, more on a busy machine)
        wait_for(adopted, timeout=360, what="the new model and its before / after")
        assert app.session.model == tab.handles["model"].value == "v1 (retrained)"
        assert (tmp_path / "labels" / "models" / "v1" / "last.pt").exists()
        wait_for(lambda: "Retrained → v1" in page.inner_text("body"), what="the result in the page")
        assert "held-out images (object-wise" in tab.handles["compare"].content
        c = app.retrain.comparison
        assert len(c.ids) == 6 and set(c.ids).isdisjoint(app.session.detector.meta["ids"]["train"])
        assert tab.handles["fixed"].options == ("-", *(f"fixed {i}" for i in c.fixed()), *(f"broken {i}" for i in c.broken()))
        tab.view.filter = "successes"
        app.browse.show(tab.client.client_id, c.ids[-1])  # what picking it in that menu does
        wait_for(lambda: tab.shown and tab.shown[0] == c.ids[-1], what="the held-out image")
        wait_for(lambda: tab.shown and tab.shown[1] == "v1 (retrained)", what="predictions refreshed")
        app.retrain.switch_model("shipped")  # and back to the earlier model
        assert app.session.detector.meta["path"].endswith("initial.pt")


GRASP_FOR_RETRAIN = [320.0, 240.0, 40.0, 18.0, 30.0]


def test_a_killed_retrain_is_reported_and_keeps_the_model(tmp_path, browser):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    store = LabelStore(tmp_path / "labels", open_cornell(DEMO_ROOT))
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store)) as app, \
            browser_page(browser, app):
        app.retrain.retrainer.iterations = 500
        tab = tab_of(app)
        app.retrain.start(tab.client.client_id)
        wait_for(lambda: app.retrain.retrainer.status.step > 0, timeout=120, what="training to run")
        app.retrain.retrainer.process.kill()  # as if the OOM killer struck
        wait_for(lambda: app.retrain.retrainer.status.state == "failed", what="the failure")
        wait_for(lambda: "Retrain failed" in tab.handles["retrain"].content, what="the report")
        message = app.retrain.retrainer.status.message
        assert app.session.model == "shipped" and "killed by SIGKILL" in message
        assert "it/s" not in message and "train:" not in message  # no progress-bar text


# --- trust: isolation, identity, errors told, clients checked (issue 11) ------------------

def test_an_error_drawing_one_tab_is_told_to_it_and_the_others_keep_working(labelled, told, monkeypatch):
    app, _ = labelled
    with raw_tabs(app, 2) as (a, b):
        real = TeachPanel.draw

        def broken(self, tab, *args):
            if tab is a:
                raise RuntimeError("injected")
            return real(self, tab, *args)
        monkeypatch.setattr(TeachPanel, "draw", broken)
        app.browse.step(a.client.client_id, 1)
        app.browse.step(b.client.client_id, 2)
        wait_for(lambda: b.shown and b.shown[0] == "pcd0002", what="tab B drawn after tab A failed")
        wait_for(lambda: any(c == a.client.client_id and t == "Error: drawing" and "injected" in body
                             for c, t, body, _ in told), what="tab A told")
        assert not any(c == b.client.client_id for c, *_ in told)
        monkeypatch.setattr(TeachPanel, "draw", real)  # the cause is gone: tab A draws again
        app.browse.step(a.client.client_id, 2)
        wait_for(lambda: a.shown and a.shown[0] == "pcd0003", what="tab A drawn again")


def test_undo_while_the_drawn_label_is_selected(labelled, told):
    app, store = labelled
    n = len(store.labels("pcd0000"))
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        tab.view.mode = "draw"
        app.edit.drag(cid, "start", np.array([250.0, 300]), np.array([250.0, 300]))
        app.edit.drag(cid, "end", np.array([250.0, 300]), np.array([300.0, 260]))
        wait_for(lambda: len(tab.labels) == n + 1, what="the drawn label redrawn")
        uid = store.labels("pcd0000")[-1].uid
        tab.view.selected = ("gt_pos", uid)
        app.mark(cid)
        wait_for(lambda: tab.drawn.get("gt_pos") is not None and uid in tab.drawn["gt_pos"][1], what="selected")
        app.edit.undo(cid)
        wait_for(lambda: len(tab.labels) == n and tab.view.selected is None, what="undone and deselected")
        app.browse.step(cid, 1)
        wait_for(lambda: tab.shown[0] == "pcd0001", what="the tab still renders")
    assert not [t for *_, t, _, error in told if error]


def test_undo_takes_back_only_this_tabs_step(labelled, told):
    app, store = labelled
    n = len(store.labels("pcd0000"))
    with raw_tabs(app, 2) as (a, b):
        app.edit.apply(a.client.client_id, lambda s, id: s.add(id, [300, 200, 30, 15, 0]))
        app.edit.apply(b.client.client_id, lambda s, id: s.add(id, [200, 300, 30, 15, 0]))
        app.edit.undo(a.client.client_id)
        labels = store.labels("pcd0000")
        assert len(labels) == n + 1
        np.testing.assert_allclose(labels[-1].grasp, [200, 300, 30, 15, 0])  # B's edit survives A's undo
        # B moves its label; B's undo of the move works, A's redo of nothing changes nothing
        app.edit.redo(a.client.client_id)
        assert len(store.labels("pcd0000")) == n + 2
        app.edit.undo(b.client.client_id)
        assert [l.grasp.tolist() for l in store.labels("pcd0000")[n:]] == [[300, 200, 30, 15, 0]]


def test_undo_of_a_label_another_tab_changed_is_refused_with_a_notice(labelled, told):
    app, store = labelled
    with raw_tabs(app, 2) as (a, b):
        app.edit.apply(a.client.client_id, lambda s, id: s.add(id, [300, 200, 30, 15, 0]))
        wait_for(lambda: any(l.grasp[0] == 300 for l in b.labels.values()), what="B sees A's label")
        label = next(l for l in b.labels.values() if l.grasp[0] == 300)
        b.view.selected = ("gt_pos", label.uid)
        app.edit.move_handle(b.client.client_id, "centre", np.array([310.0, 210.0]))
        app.edit.undo(a.client.client_id)
        assert any(c == a.client.client_id and t == "Not undone" and label.uid in body for c, t, body, _ in told)
        np.testing.assert_allclose(store.labels("pcd0000")[-1].grasp, [310, 210, 30, 15, 0])


def test_another_tabs_delete_never_moves_this_tabs_selection(labelled, told):
    app, store = labelled
    with raw_tabs(app, 2) as (a, b):
        a.view.selected = ("gt_pos", "o2")
        b.view.selected = ("gt_pos", "o1")
        app.edit.delete(b.client.client_id)  # B deletes the label before A's
        wait_for(lambda: "o1" not in a.labels, what="A redrawn")
        assert a.view.selected == ("gt_pos", "o2")
        app.edit.delete(a.client.client_id)  # removes the label A chose, not the one now at its place
        assert {e["index"] for e in store.read("pcd0000")["removed"]} == {1, 2}
        # B deletes A's selected label: A's selection is cleared, and A is told
        a.view.selected = ("gt_pos", "o3")
        app.mark(a.client.client_id)
        wait_for(lambda: "o3" in a.labels, what="A redrawn")
        b.view.selected = ("gt_pos", "o3")
        app.edit.delete(b.client.client_id)
        wait_for(lambda: a.view.selected is None, what="A's selection cleared")
        assert any(c == a.client.client_id and t == "Selection cleared" for c, t, *_ in told)
        app.edit.delete(a.client.client_id)  # nothing selected: nothing removed
        assert {e["index"] for e in store.read("pcd0000")["removed"]} == {1, 2, 3}


def test_an_unreadable_image_is_marked_skipped_and_told(tmp_path, told):
    root = tmp_path / "demo"
    shutil.copytree(DEMO_ROOT, root)
    png = (root / "pcd0004r.png").read_bytes()
    (root / "pcd0004r.png").write_bytes(png[:len(png) // 3])  # truncated: the header reads, the pixels do not
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    store = LabelStore(tmp_path / "labels", open_cornell(root))
    with running(Session(open_entries(root), untrained_detector(), labels=store), score=True) as app:
        wait_for(lambda: (len(app.scored()), len(app.session.failed)) == (29, 1), timeout=120,
                 what="every other image scored")
        assert "cannot decode image" in app.session.failed["pcd0004"]
        with raw_tabs(app, 1) as (tab,):
            cid = tab.client.client_id
            wait_for(lambda: "1 unreadable" in tab.handles["dataset"].content, what="the summary's count")
            app.browse.jump(cid, "pcd0004")
            wait_for(lambda: "cannot be shown" in tab.handles["position"].content, what="the notice")
            assert tab.shown is None and "pcd0004r.png" in tab.handles["position"].content
            app.browse.step(cid, 1)
            wait_for(lambda: tab.shown and tab.shown[0] == "pcd0005", what="the next image")
            tab.view.filter = "failures"
            app.mark(cid)
            wait_for(lambda: tab.shown and tab.shown[0] != "pcd0004", what="the failure filter")
            assert "pcd0004" not in app.shown_ids(tab.view)


def test_a_tampered_corrections_file_shows_its_image_read_only(labelled, told):
    app, store = labelled
    (store.directory).mkdir(parents=True, exist_ok=True)
    (store.directory / "pcd0000.json").write_text('{"id": "pcd0000", "revision": 1, "added": '
                                                 '[{"grasp": [NaN, 1, 2, 3, 4], "source": "added"}]}')
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        wait_for(lambda: "Read-only" in tab.handles["position"].content, what="the notice")
        assert "pcd0000.json" in tab.handles["position"].content
        assert len(tab.labels) == len(store.dataset["pcd0000"].pos)  # the originals are shown
        tab.view.selected = ("gt_pos", "o0")
        app.edit.delete(cid)
        assert any(t == "Not saved" and "pcd0000.json" in body for _, t, body, _ in told)
        app.browse.step(cid, 1)  # the next image is editable
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0001", what="the next image")
        app.edit.apply(cid, lambda s, id: s.add(id, [300, 200, 30, 15, 0]))
        assert store.read("pcd0001")["revision"] == 1


def test_failed_saves_and_exports_say_why_and_lose_nothing(labelled, told, monkeypatch):
    import errno

    import grasp_viz.labels as labels_module

    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        app.edit.apply(cid, lambda s, id: s.add(id, [300, 200, 30, 15, 0]))
        saved = store.read("pcd0000")

        def full(path, text):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        write = labels_module.atomic_write_text
        monkeypatch.setattr(labels_module, "atomic_write_text", full)
        tab.view.mode = "draw"
        app.edit.drag(cid, "start", np.array([250.0, 300]), np.array([250.0, 300]))
        app.edit.drag(cid, "end", np.array([250.0, 300]), np.array([300.0, 260]))
        assert told[-1][1] == "Not saved" and "No space left on device" in told[-1][2] and "pcd0000.json" in told[-1][2]
        assert store.read("pcd0000") == saved and len(tab.view.undo["pcd0000"]) == 1
        app.edit.undo(cid)  # an undo that cannot be written stays on the stack
        assert told[-1][1] == "Not undone" and len(tab.view.undo["pcd0000"]) == 1
        monkeypatch.setattr(labels_module, "atomic_write_text", write)  # the disk has room again
        app.edit.undo(cid)
        assert store.read("pcd0000")["added"] == []

        def no_room(self, out_dir):
            raise OSError(errno.ENOSPC, "No space left on device", str(out_dir))
        monkeypatch.setattr(labels_module.LabelStore, "export_cornell", no_room)
        app.edit.export(cid)
        assert told[-1][1] == "Not exported" and "No space left on device" in told[-1][2]


def test_a_labels_folder_under_a_file_is_told_not_a_traceback(tmp_path, told):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    (tmp_path / "file").write_text("x")
    store = LabelStore(tmp_path / "file" / "labels", open_cornell(DEMO_ROOT))
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store)) as app, \
            raw_tabs(app, 1) as (tab,):
        app.edit.apply(tab.client.client_id, lambda s, id: s.add(id, [300, 200, 30, 15, 0]))
        assert told[-1][1] == "Not saved" and "Not a directory" in told[-1][2]


def test_a_handle_dropped_outside_the_image_is_refused(labelled, told):
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        tab.view.selected = ("gt_pos", "o0")
        app.edit.move_handle(cid, "centre", np.array([5000.0, 240.0]))
        assert told[-1][1] == "Not saved" and "outside the 640x480 image" in told[-1][2]
        tab.view.selected = ("gt_pos", "o0")
        app.edit.move_handle(cid, "p1", np.array([np.nan, 240.0]))
        assert told[-1][1] == "Not saved" and "finite" in told[-1][2]
        assert store.read("pcd0000")["revision"] == 0


@pytest.mark.parametrize("origin, host, ok", [
    (None, "127.0.0.1:8080", True),  # no web page: a local script
    ("http://127.0.0.1:8080", "127.0.0.1:8080", True),
    ("http://localhost:8080", "localhost:8080", True),
    ("http://[::1]:8080", "[::1]:8080", True),
    ("http://evil.example", "127.0.0.1:8080", False),
    ("http://127.0.0.1:9999", "127.0.0.1:8080", False),  # another local server's page
    ("http://evil.example:8080", "evil.example:8080", False),  # DNS rebinding
    ("null", "127.0.0.1:8080", False),  # a sandboxed frame or a file:// page
    ("http://127.0.0.1:8080", None, False),
])
def test_same_origin(origin, host, ok):
    from grasp_viz.app import same_origin

    assert same_origin(origin, host, "127.0.0.1") is ok


def test_a_websocket_from_another_sites_page_is_refused(labelled):
    app, store = labelled
    port = app.server.get_port()
    evil = RawTab(app, origin="http://evil.example")  # closed before any message of it is read
    assert evil.closed.wait(10) and evil.close_code == 1008
    time.sleep(0.5)
    assert not app.tabs
    own = RawTab(app, origin=f"http://127.0.0.1:{port}").open()
    wait_for(lambda: len(app.tabs) == 1, what="the own page's tab")
    assert not own.closed.is_set()
    own.close()


def test_values_that_no_control_offers_are_refused(labelled, told):
    app, _ = labelled
    client = RawTab(app).open()
    wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
    (tab,) = app.tabs.values()
    tab.view.teach = True
    client.set(tab.handles["teach_gt"], "GT -99")
    wait_for(lambda: any(t == "Refused" and "GT -99" in body for _, t, body, _ in told), what="the refusal")
    assert tab.view.teach_gt == 0 and tab.handles["teach_gt"].value == "GT 0"
    slider = next(h for h in tab.client.gui._gui_input_handle_from_uuid.values() if getattr(h, "label", "") == "Score ≥")
    client.set(slider, float("nan"))
    wait_for(lambda: any(t == "Refused" and "nan" in body for _, t, body, _ in told), what="NaN refused")
    client.set(slider, 7.0)  # past the slider's range
    wait_for(lambda: any(t == "Refused" and "7.0" in body for _, t, body, _ in told), what="7.0 refused")
    assert tab.view.score_threshold == pytest.approx(0.3)
    app.browse.step(tab.client.client_id, 1)
    wait_for(lambda: tab.shown[0] == "pcd0001", what="the tab still renders")
    client.close()


def test_a_render_between_a_value_and_its_callback_leaves_the_value_to_the_callback(labelled, told):
    # viser stores a client's value before it runs the callback in a thread pool: a render in
    # that gap once put the dropdown back to the view's value, and the callback then saw no
    # change -- a refusal never told (seen once in CI under load). Here the gap is held open:
    # the callback waits for the tab's control lock while the test holds it.
    app, _ = labelled
    client = RawTab(app).open()
    wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
    (tab,) = app.tabs.values()
    teach = next(p for p in app.panels if p.tab == "Teach")
    draws, draw = [0], teach.draw
    teach.draw = lambda *a: (draw(*a), draws.__setitem__(0, draws[0] + 1))
    handle = tab.handles["teach_gt"]
    with tab.controls:  # the callback waits here, after viser stored the value
        client.set(handle, "GT -99")
        wait_for(lambda: handle.value == "GT -99", what="viser storing the value")
        before = draws[0]
        app.mark(tab.id)
        # (a write by the server runs the callbacks in its own thread: a render that wrote
        # would wait here for the lock, with the value already put back)
        wait_for(lambda: draws[0] > before or handle.value != "GT -99", what="a render in the gap")
        assert handle.value == "GT -99"  # the render left the client's value to its callback
    wait_for(lambda: any(t == "Refused" and "GT -99" in body for _, t, body, _ in told), what="the refusal")
    assert tab.view.teach_gt == 0 and handle.value == "GT 0"
    client.close()


@pytest.mark.scoring
def test_after_a_model_switch_every_figure_follows_the_model(labelled):
    app, _ = labelled
    with raw_tabs(app, 1) as (tab,):
        wait_for(lambda: len(app.scored()) == 30, timeout=120, what="scored with the first model")
        wait_for(lambda: "scored 30 / 30 with shipped" in tab.handles["position"].content, what="the header")
        torch.manual_seed(1)
        app.retrain.set_model(Detector(FCGN().eval(), AnchorConfig(), {}), "other")
        wait_for(lambda: "model **other**" in tab.handles["position"].content, timeout=120, what="the new model named")
        # the header is drawn before the summary in one render: wait for both, not one then assert
        wait_for(lambda: "scored 30 / 30 with other" in tab.handles["position"].content and
                 "30 of 30 images scored" in tab.handles["dataset"].content, timeout=120, what="every image scored again")
        assert tab.shown[1] == "other"
        for e in app.session.entries:  # each image scored by each model (untrained heads: tiny outputs)
            assert not np.array_equal(app.session._predictions[(e.id, "shipped")].deltas,
                                      app.session._predictions[(e.id, "other")].deltas)
        app.retrain.switch_model("shipped")  # back: its results are still cached, named as they are
        wait_for(lambda: "model **shipped**" in tab.handles["position"].content and
                 "scored 30 / 30 with shipped" in tab.handles["position"].content, timeout=120,
                 what="back to the first model")


@pytest.mark.scoring
def test_a_tab_follows_edits_made_by_another_process(labelled):
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        n = len(tab.labels)
        store.add("pcd0000", [300, 200, 30, 15, 0])  # as a second `serve` on the same folder would: no mark()
        wait_for(lambda: len(tab.labels) == n + 1, timeout=120, what="the tab redrawn with the other edit")
