"""The panels' behaviour (issue 13), on raw tabs (no browser) unless a layout is checked."""

import io
import time
import zipfile

import numpy as np

from apptools import RawTab, browser_page, raw_tabs, running, untrained_detector, wait_for

from grasp_viz.app import App
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.session import Session, open_entries
from grasp_viz.view import View, handle_points


def test_jump_reads_any_spelling_leaves_the_filter_and_tells_errors_in_red(labelled, told):
    app, _ = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        app.browse.jump(cid, "12")
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0012", what="12")
        app.browse.jump(cid, "pcd0003")
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0003", what="pcd0003")
        tab.view.filter = "successes"  # an untrained model: no success, the filter shows nothing
        assert "pcd0007" not in app.shown_ids(tab.view)
        app.browse.jump(cid, "0007")
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0007", what="0007, the filter left")
        assert tab.view.filter == "all" == tab.handles["filter"].value
        assert any(t == "Filter off" and "pcd0007" in body and not error for _, t, body, error in told)
        app.browse.jump(cid, "pcd0150")  # the demo set stops at pcd0029
        assert told[-1][1] == "Unknown id" and "'pcd0150'" in told[-1][2] and told[-1][3] is True
        assert tab.shown[0] == "pcd0007"


def test_jump_waits_for_enter_not_each_keystroke(labelled):
    app, _ = labelled
    client = RawTab(app).open()
    wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
    (tab,) = app.tabs.values()
    client.set(tab.handles["jump"], "1")  # typing "15": the first keystroke goes nowhere
    client.set(tab.handles["jump"], "15")
    wait_for(lambda: tab.handles["jump"].value == "15", what="the typed text")
    time.sleep(0.5)
    assert tab.view.index == 0
    form = next(f for f in tab.client.gui._container_handle_from_uuid.values() if type(f).__name__ == "GuiFormHandle")
    client.send({"type": "GuiFormSubmitMessage", "uuid": form._impl.uuid})  # Enter
    wait_for(lambda: tab.shown and tab.shown[0] == "pcd0015", what="the jump on Enter")
    client.close()


def test_a_repeated_click_cycles_through_the_rectangles_under_it(labelled):
    app, _ = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        tab.view.score_threshold, tab.view.top_k = 0.0, 2000
        app.mark(cid)
        wait_for(lambda: "pred" in tab.drawn and len(tab.drawn["pred"][1]) > 100, what="every prediction")
        point = app.session.entries[0].pos[0, :2]
        app.selection.click(cid, point)
        wait_for(lambda: tab.view.selected is not None, what="a selection")
        n = len(tab.under)
        assert n > 2 and tab.view.selected == tab.under[0]
        seen = [tab.view.selected]
        for _ in range(n):
            app.selection.click(cid, point)  # a repeat
            seen.append(tab.view.selected)
        assert seen[:n] == tab.under and seen[n] == tab.under[0]  # every one once, then round again
        kinds = [kind for kind, _ in tab.under]
        assert "gt_neg" not in kinds or kinds.index("gt_neg") > max(i for i, k in enumerate(kinds) if k != "gt_neg")
        wait_for(lambda: f"1 of {n} under the click" in tab.handles["details"].content, what="the details")
        assert tab.overlays.sent["/overlay/selected"][0] is True  # drawn highlighted
        app.selection.click(cid, point + 50.0)  # elsewhere: starts over there
        assert tab.view.selected == (tab.under[0] if tab.under else None)


def test_a_handle_edit_keeps_the_label_selected_and_details_say_where_it_comes_from(labelled):
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        tab.view.selected = ("gt_pos", "o1")
        label = tab.labels["o1"]
        app.edit.move_handle(cid, "p1", handle_points(label.grasp)["p1"] + [4.0, -2.0])
        copy = store.labels("pcd0000")[-1]
        assert copy.source == "added" and tab.view.selected == ("gt_pos", copy.uid)  # the edited copy, selected
        wait_for(lambda: "edited copy of cpos row 1" in tab.handles["details"].content, what="its provenance")
        app.edit.move_handle(cid, "centre", copy.grasp[:2] + 3.0)  # and the next handle edit moves it again
        assert tab.view.selected == ("gt_pos", copy.uid)
        np.testing.assert_allclose(store.labels("pcd0000")[-1].grasp[:2], copy.grasp[:2] + 3.0)
        wait_for(lambda: tab.overlays.sent["/overlay/corrected"][0] is True, what="corrections in their own style")
        assert len(tab.overlays.sent["/overlay/corrected"][-1]) == 4  # one rectangle: the copy


def test_accept_warns_about_a_duplicate_and_accept_all_says_how_many(labelled, told):
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        s = app.session.scored("pcd0000")
        anchor = int(s.order[0])
        store.add("pcd0000", s.prediction.grasps[anchor])  # a label where the prediction is
        n = len(store.labels("pcd0000"))
        app.mark(cid)
        wait_for(lambda: len(tab.labels) == n, what="the label drawn")
        tab.view.selected = ("pred", anchor)
        app.edit.accept(cid)
        assert told[-1][1] == "Not accepted: already labelled" and f"GT positive {n - 1} covers" in told[-1][2]
        assert len(store.labels("pcd0000")) == n
        tab.view.score_threshold = 1.0
        app.edit.accept_all(cid)
        assert told[-1][1] == "Nothing accepted" and "score ≥ 1.00" in told[-1][2]
        tab.view.score_threshold = 0.0
        app.edit.accept_all(cid)
        taken = len(store.labels("pcd0000")) - n
        assert taken > 0 and told[-1][1] == f"Accepted {taken}" and f"{taken} predictions of pcd0000" in told[-1][2]


def test_export_sends_one_zip_and_names_the_folder(labelled, told, monkeypatch):
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        sent = []
        monkeypatch.setattr(tab.client, "send_file_download", lambda name, data: sent.append((name, data)))
        store.add("pcd0000", [300, 200, 30, 15, 0])
        app.edit.export(tab.client.client_id)
        ((name, data),) = sent
        names = zipfile.ZipFile(io.BytesIO(data)).namelist()
        assert name.endswith(".zip") and "labels.json" in names and "pcd0000cpos.txt" in names and len(names) == 61
        assert told[-1][1] == "Exported" and str(store.directory / "export") in told[-1][2]


def test_teach_overlays_follow_the_page_the_show_all_switch_and_the_tab(labelled):
    from grasp_viz.app.teach import TEACH
    from grasp_viz.teach import WALKTHROUGH

    app, _ = labelled

    def visible(tab):
        return {name.split("/")[-1] for name, state in tab.overlays.sent.items()
                if name.startswith("/overlay/teach/") and state[0]}

    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        assert visible(tab) == set()  # the Browse tab: none
        app.show_tab(cid, "Teach")
        wait_for(lambda: visible(tab) == set(WALKTHROUGH[0].layers), what="page 1's overlays")
        tab.view.step = 6
        app.mark(cid)
        wait_for(lambda: "gt" in visible(tab) and visible(tab) <= set(WALKTHROUGH[6].layers), what="page 7's overlays")
        iou_drawn = "iou" in visible(tab)  # drawn exactly when the text counts IoU positives
        assert iou_drawn != ("gives a positive to 0 of" in tab.handles["teach_text"].content)
        tab.view.teach_all = True
        app.mark(cid)
        wait_for(lambda: visible(tab) >= set(TEACH) - {"decoded", "iou", "mined"} and len(visible(tab)) > 4,
                 what="all of them")
        app.show_tab(cid, "Browse")
        wait_for(lambda: visible(tab) == set(), what="none outside the Teach tab")
        assert tab.handles["tab Teach"].visible is False and tab.handles["tab Browse"].visible is True


def test_teach_explains_a_stride_16_model_on_its_own_cells():
    # the panel's matching and cell are the loaded model's: 16 px cells of a 20 x 20 grid
    import torch

    from grasp_viz.anchors import AnchorConfig
    from grasp_viz.augment import warp_grasps
    from grasp_viz.detector import Detector, input_transform
    from grasp_viz.network import FCGN
    from grasp_viz.teach import explain_gt

    torch.manual_seed(0)
    detector = Detector(FCGN(output_stride=16).eval(), AnchorConfig(stride=16), {})
    with running(Session(open_entries(DEMO_ROOT), detector)) as app, raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        app.show_tab(cid, "Teach")
        tab.view.teach, tab.view.teach_gt = True, 1
        app.mark(cid)
        entry = app.session.entries[app.session.index_of[tab.shown[0]]]
        gt = warp_grasps(entry.pos, input_transform(app.session.image(entry.id).shape[:2]))[1]
        expected = explain_gt(gt, (20, 20), AnchorConfig(stride=16))
        assert f"/ 16) = {expected.column}" in expected.text
        wait_for(lambda: expected.text in tab.handles["teach_text"].content, what="the stride-16 explanation")
        wait_for(lambda: "/overlay/teach/cell" in tab.overlays.sent, what="the cell drawn")
        segments = tab.overlays.sent["/overlay/teach/cell"][4]  # (4, 2, 3): a square, image pixels
        crop_scale = np.linalg.norm(input_transform(app.session.image(entry.id).shape[:2])[:, 0])
        np.testing.assert_allclose(np.linalg.norm(segments[:, 1, :2] - segments[:, 0, :2], axis=1),
                                   16 / crop_scale, rtol=1e-5)


def test_a_slider_move_resends_only_the_predictions(labelled):
    app, _ = labelled
    with raw_tabs(app, 1) as (tab,):
        cid = tab.client.client_id
        tab.view.layers |= {"anchors", "grid"}
        app.mark(cid)
        wait_for(lambda: tab.overlays.sent.get("/overlay/anchors", (False,))[0], what="anchors drawn")
        time.sleep(0.5)
        sent, add = [], tab.client.scene.add_line_segments
        tab.client.scene.add_line_segments = lambda name, *a, **k: (sent.append(name), add(name, *a, **k))[1]
        assert len(tab.drawn["pred"][1]) == 10
        tab.view.top_k = 3  # as the Top-K slider does
        app.mark(cid)
        wait_for(lambda: sent, what="a redraw")
        assert len(tab.drawn["pred"][1]) == 3
        time.sleep(0.5)
        assert sent and set(sent) <= {"/overlay/pred_ok", "/overlay/pred_wrong", "/overlay/top1_ok", "/overlay/top1_wrong"}


def test_the_last_slider_value_wins_even_when_an_earlier_one_is_slow(labelled, monkeypatch):
    app, _ = labelled

    def slow(self, name, value):
        if name == "score_threshold" and value == 0.5:
            time.sleep(1.0)  # the first value's callback is overtaken by the second's
        object.__setattr__(self, name, value)

    client = RawTab(app).open()
    wait_for(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).shown, what="the tab")
    (tab,) = app.tabs.values()
    monkeypatch.setattr(View, "__setattr__", slow)
    slider = next(h for h in tab.client.gui._gui_input_handle_from_uuid.values() if getattr(h, "label", "") == "Score ≥")
    client.set(slider, 0.5)
    time.sleep(0.2)
    client.set(slider, 0.7)
    time.sleep(2.0)
    assert tab.view.score_threshold == 0.7 == slider.value
    client.close()


def test_plots_have_numeric_axes_labels_and_bars(labelled):
    app, _ = labelled
    with raw_tabs(app, 1) as (tab,):
        for name in ("plot_jaccard", "plot_scores"):
            plot = tab.handles[name]
            assert plot.scales["x"]["time"] is False and all(axis["label"] for axis in plot.axes)
        x, correct, wrong = tab.handles["plot_scores"].data
        assert len(x) == 4 * 10 and (np.diff(x) >= 0).all()
        assert correct.sum() + wrong.sum() == 2 * len(app.scored())  # each bar's top: two points at its count


def test_the_header_and_the_selection_lead_the_panel_and_only_essentials_are_open(tmp_path, browser):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    store = LabelStore(tmp_path / "labels", open_cornell(DEMO_ROOT))
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store)) as app, \
            browser_page(browser, app) as page:
        (tab,) = app.tabs.values()
        wait_for(lambda: "1 / 30" in page.inner_text("body"), what="the header")
        tab.view.selected = ("gt_pos", "o0")
        app.mark(tab.client.client_id)
        wait_for(lambda: page.get_by_text("Selected: GT positive 0").count() > 0, what="the details")

        def under_header() -> bool:  # positions once the panel has laid out (CI once read them mid-layout)
            header = page.get_by_text("1 / 30").first.bounding_box()
            selected = page.get_by_text("Selected: GT positive 0").first.bounding_box()
            return header["y"] < selected["y"] < header["y"] + header["height"] + 80

        wait_for(under_header, timeout=10.0, what="the selection directly under the header")
        assert page.get_by_text("Jump to id").first.is_visible() and page.get_by_text("Score ≥").first.is_visible()
        for hidden in ("Export corrected set", "Fine-tune", "Accuracy vs Jaccard threshold", "Confirm (C)"):
            assert not page.get_by_text(hidden).first.is_visible(), hidden
        box = page.locator("xpath=//*[text()='Jump to id']/following::input[1]")
        box.fill("0003")
        box.press("Enter")  # the form submits on Enter
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0003", what="the jump on Enter")
        page.get_by_text("Teach", exact=True).first.click()
        wait_for(lambda: tab.view.tab == "Teach", what="the Teach tab")
        assert page.get_by_text("Click a rectangle to see its details").first.is_visible()  # on every tab
        page.get_by_text("Jump to id").first.wait_for(state="hidden", timeout=10000)  # Browse's folders go


def test_a_render_writes_a_control_only_for_a_new_view_value_the_control_lacks():
    from types import SimpleNamespace

    from grasp_viz.app.panel import Tab

    class Control:  # counts the server's writes, each of which would rerun the callbacks
        def __init__(self, value):
            self._value, self.writes = value, 0

        @property
        def value(self):
            return self._value

        @value.setter
        def value(self, value):
            self._value, self.writes = value, self.writes + 1

    tab = Tab(SimpleNamespace(scene=None))
    tab.handles["gt"] = control = Control("GT 0")
    tab.show("gt", "GT 0")
    assert control.writes == 0  # already shown
    control._value = "GT -99"  # a client's value, its callback not yet run
    tab.show("gt", "GT 0")  # a render of the view as it was
    assert control.value == "GT -99" and control.writes == 0  # left to the callback
    control._value = "GT 2"  # a client's valid choice, applied to the view
    tab.show("gt", "GT 2")
    assert control.writes == 0  # the control already holds it
    tab.show("gt", "GT 3")  # the view moved (a click on a label)
    assert control.value == "GT 3" and control.writes == 1


def test_a_selection_made_while_a_frame_is_drawn_waits_for_the_next_frame(labelled):
    """The frame is the render thread's own, and what it left is read in that thread, before a
    next frame (which judges the selection, and clears it: no such label) can run."""
    app, store = labelled
    with raw_tabs(app, 1) as (tab,):
        wait_for(lambda: tab.shown is not None, what="the first frame")
        header, frame = app._header, {}

        def header_then_select(*args):  # mid-frame, after its labels were read, an event selects
            if frame.get("drawing") and "selected" not in frame:  # a label stored since (a handle
                frame["selected"] = True                           # edit's copy), once
                tab.view.selected = ("gt_pos", "stored-later")
            return header(*args)

        def render_then_look(t):  # a frame already under way when this was set selects nothing
            frame["drawing"] = True
            try:
                App.render(app, t)  # the selection and edit panels drew the newer selection: KeyError
            except Exception as error:
                frame["error"] = error
                raise
            finally:
                frame["drawing"] = False
                if frame.get("selected") and "left" not in frame:
                    frame["left"] = (t.view.selected, dict(t.overlays.sent))

        app._header, app.render = header_then_select, render_then_look
        try:
            app.mark(tab.id)
            wait_for(lambda: "left" in frame, what="a frame in which the selection changed")
        finally:
            del app._header, app.render
        selected, sent = frame["left"]
        assert "error" not in frame and selected == ("gt_pos", "stored-later")  # kept for the next frame to judge
        assert not any(name.startswith("/overlay/handles/") for name in sent)  # none selected in it
        assert sent["/overlay/selected"][0] is False
