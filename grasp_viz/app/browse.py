"""The Browse panel: which image (previous / next, jump to an id, the filter), which layers
and thresholds, and the overlays of the image's labels, the network's input, anchors and
predictions."""

from __future__ import annotations

import numpy as np

from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.app.scene import OVERLAY_Z, grid_segments, to_image
from grasp_viz.predictions import coverage, matched
from grasp_viz.view import (LAYERS, STYLES, View, filters, image_summary, legend_html, parse_id,
                            shown_predictions)

NEXT_KEY, PREVIOUS_KEY = "N", "P"  # not W/A/S/D/Q/E or the arrows: viser's camera uses those


class BrowsePanel(Panel):
    def build(self, tab: Tab) -> None:
        app, gui, view, h, cid = self.app, tab.client.gui, tab.view, tab.handles, tab.id

        def on(handle, apply):
            return app.control(cid, handle, apply)

        with gui.add_folder("Browse"):
            app.buttons(cid, gui.add_button_group("Image", ("◀ previous (P)", "next (N) ▶")),
                        {"◀ previous (P)": lambda c: self.step(c, -1), "next (N) ▶": lambda c: self.step(c, 1)})
            # A form: the id is read on Enter or Go, not on every keystroke (a half-typed id).
            with gui.add_form(None) as form:
                h["jump"] = gui.add_text("Jump to id", "", hint="150, 0150 or pcd0150; Enter or Go")
                gui.add_button("Go").on_click(app.guarded(cid, "Go", lambda _: form.submit()))
            form.on_submit(app.guarded(cid, "Jump to id", lambda _: self.jump(cid, h["jump"].value)))
            h["filter"] = on(gui.add_dropdown("Show", filters(app.compare is not None), initial_value=view.filter),
                             lambda v: self.set_filter(view, v))
            gui.add_button("Reset view").on_click(app.guarded(cid, "Reset view", lambda _: app.reset_camera(tab)))
            h["image"] = gui.add_markdown("")
        with gui.add_folder("Layers"):
            session = app.session
            if session.external is not None:
                names = [e.image_path.name for e in session.entries]
                h["external"] = gui.add_markdown(f"**{session.model}**: {coverage(*matched(session.external, names, ''), len(names))}. "
                                                 "The grid, anchor and matching layers are the embedded model's.")
            h["legend"] = gui.add_html(legend_html(STYLES))
            for name, label in LAYERS.items():
                on(gui.add_checkbox(label, name in view.layers),
                   lambda v, name=name: view.layers.add(name) if v else view.layers.discard(name))
        with gui.add_folder("Predictions and metric"):
            on(gui.add_slider("Score ≥", 0.0, 1.0, 0.01, view.score_threshold), lambda v: setattr(view, "score_threshold", v))
            on(gui.add_slider("Top-K", 1, 2000, 1, view.top_k), lambda v: setattr(view, "top_k", int(v)))
            on(gui.add_slider("Jaccard >", 0.05, 0.75, 0.05, view.jaccard_threshold), lambda v: setattr(view, "jaccard_threshold", v))
            on(gui.add_slider("Angle < (deg)", 5.0, 45.0, 1.0, view.angle_threshold), lambda v: setattr(view, "angle_threshold", v))
        app.command(cid, "Next image", NEXT_KEY, None, lambda c: self.step(c, 1))
        app.command(cid, "Previous image", PREVIOUS_KEY, None, lambda c: self.step(c, -1))

    # --- navigation ----------------------------------------------------------------------

    def set_filter(self, view: View, value: str) -> None:
        view.filter, view.index, view.gallery_page = value, 0, 0

    def step(self, client_id: int, delta: int) -> None:
        tab = self.app.tabs[client_id]
        tab.view.index += delta
        tab.view.selected = None
        self.app.mark(client_id)

    def jump(self, client_id: int, text: str) -> None:
        """Go to the image a user typed ("150", "0150", "pcd0150"), among all images: one the
        filter hides is shown with the filter off, and the user is told so."""
        app, session = self.app, self.app.session
        if not text.strip():
            return
        image_id = parse_id(text, session.index_of)
        if image_id is None:
            app.tell(client_id, "Unknown id", f"no image is called {text.strip()!r} (try 150, 0150 or pcd0150)")
            return
        self.open(client_id, image_id)

    def open(self, client_id: int, image_id: str) -> None:
        """Show an image: under the tab's filter if it is among its images, else with the
        filter off, saying so."""
        app, tab = self.app, self.app.tabs[client_id]
        ids = app.shown_ids(tab.view)
        if image_id not in ids:
            app.tell(client_id, "Filter off", f"{image_id} is not among the '{tab.view.filter}' images: "
                     "showing all images", error=False)
            self.show(client_id, image_id)
            return
        tab.view.index, tab.view.selected = ids.index(image_id), None
        app.mark(client_id)

    def show(self, client_id: int, image_id: str) -> None:
        """Go to an image whatever the filter (it becomes "all")."""
        tab = self.app.tabs[client_id]
        tab.view.filter, tab.view.index, tab.view.selected = "all", self.app.session.index_of[image_id], None
        if "filter" in tab.handles:
            tab.handles["filter"].value = "all"
        self.app.mark(client_id)

    # --- drawing -------------------------------------------------------------------------

    def draw(self, tab: Tab, frame: Frame) -> None:
        """Every overlay of the tab's View, one line-segments node per style (``STYLES``)."""
        view, overlays, session = tab.view, tab.overlays, self.app.session
        layers, s, entry, matrix = view.layers, frame.scored, frame.entry, frame.matrix
        p = s.prediction
        stride = session.detector.anchors.stride
        drawn = {}  # swapped in whole at the end: a click meanwhile hit-tests the last frame, not half of this one

        def rects(style, grasps, visible=True):
            _, colour, width = STYLES[style]
            overlays.rects(f"/overlay/{style}", grasps, colour, visible, width)

        labelled = entry.pos is not None
        gt = labelled and "gt_pos" in layers
        original = np.array([label.source == "original" for label in tab.labels.values()], bool)
        pos = entry.pos if labelled else np.zeros((0, 5))
        rects("gt_pos", pos[original] if gt else pos[:0], gt)
        rects("corrected", pos[~original] if gt else pos[:0], gt and (~original).any())
        if gt:  # labels are known by uid
            drawn["gt_pos"] = (pos, np.array(list(tab.labels), dtype=object))
        neg = labelled and "gt_neg" in layers
        rects("gt_neg", entry.neg if neg else np.zeros((0, 5)), neg)
        if neg:  # negatives by row
            drawn["gt_neg"] = (entry.neg, np.arange(len(entry.neg)))

        h, w = p.grid
        crop = np.array([[(w * stride - 1) / 2, (h * stride - 1) / 2, w * stride, h * stride, 0.0]])
        rects("crop", to_image(crop, matrix), "crop" in layers)
        _, colour, width = STYLES["grid"]
        overlays.lines("/overlay/grid", grid_segments(matrix, p.grid, stride) if "grid" in layers else [],
                       colour, "grid" in layers, width)
        rects("anchors", s.anchors, "anchors" in layers)
        k = session.detector.anchors.k
        cell = view.cell if view.cell is not None else (h // 2) * w + w // 2
        rects("cell_anchors", s.anchors[cell * k:(cell + 1) * k], "cell_anchors" in layers)
        positive = np.nonzero(s.matches >= 0)[0]
        rects("matched", s.anchors[positive], "matched" in layers and labelled)
        links = np.zeros((0, 2, 3), np.float32)
        if "matched" in layers and labelled and len(positive):
            a, g = s.anchors[positive, :2], entry.pos[s.matches[positive], :2]
            links = np.stack([np.c_[a, np.full(len(a), OVERLAY_Z)], np.c_[g, np.full(len(g), OVERLAY_Z)]], 1)
        overlays.lines("/overlay/links", links, STYLES["matched"][1], len(links) > 0, 1.0)

        # Correct / wrong by the rectangle metric; an image without labels shows them all as
        # "correct" (the legend says so): nothing to score them against.
        shown = shown_predictions(s, view) if "predictions" in layers else np.zeros(0, int)
        ok = s.correct(view.jaccard_threshold, view.angle_threshold)[shown] if labelled else np.ones(len(shown), bool)
        top = len(shown) > 0 and shown[0] == s.top1
        rest, rest_ok = (shown[1:], ok[1:]) if top else (shown, ok)
        rects("pred_ok", p.grasps[rest[rest_ok]], len(rest) > 0)
        rects("pred_wrong", p.grasps[rest[~rest_ok]], len(rest) > 0)
        rects("top1_ok", p.grasps[shown[:1]], top and ok[0])
        rects("top1_wrong", p.grasps[shown[:1]], top and not ok[0])
        if len(shown):
            drawn["pred"] = (p.grasps[shown], shown)
        tab.drawn = drawn
        tab.handles["image"].content = image_summary(s, entry, view)
