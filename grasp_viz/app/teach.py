"""The Teach panel: the paper's mechanism on the image on screen -- a GT's cell, its anchors,
the matched one, eq. (2) and its inverse, hard negatives, IoU matching -- with the numbers of
``grasp_viz.teach`` (the library's own matching, coder and loss) and their overlays."""

from __future__ import annotations

import numpy as np

from grasp_viz.anchors import AnchorConfig
from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.app.scene import to_image
from grasp_viz.augment import warp_grasps
from grasp_viz.matching import UNMATCHED
from grasp_viz.teach import (WALKTHROUGH, decode_steps, explain_gt, iou_text, iou_vs_paper, matching_stats,
                             mined_negatives)
from grasp_viz.view import legend_html

# Teaching layer -> (legend text, colour, width): mostly Paul Tol's "muted" colours, none of
# them near a Browse overlay's (the Teach tab draws over those; tests/test_view.py checks).
TEACH = {"gt": ("the chosen GT", (51, 34, 136), 3.5),
         "cell": ("its cell", (136, 34, 85), 3.0),
         "anchors": ("the cell's k anchors (live k, size)", (153, 153, 51), 2.0),
         "matched": ("the matched anchor", (204, 0, 204), 3.5),
         "mined": ("hard negatives (3N)", (170, 68, 153), 1.5),
         "decoded": ("decoded at the GT's anchor", (221, 204, 119), 3.0),
         "iou": ("IoU ≥ 0.5 positives", (64, 64, 64), 2.5)}


class TeachPanel(Panel):
    tab = "Teach"

    def build(self, tab: Tab) -> None:
        """A GT, k and anchor size, and the walkthrough."""
        app, gui, view, h, cid = self.app, tab.client.gui, tab.view, tab.handles, tab.id

        def on(handle, apply):
            return app.control(cid, handle, apply)

        on(gui.add_checkbox("Teaching overlays", view.teach), lambda v: setattr(view, "teach", v))
        on(gui.add_checkbox("Show all (not only this page's)", view.teach_all), lambda v: setattr(view, "teach_all", v))
        h["teach_legend"] = gui.add_html(legend_html(TEACH))
        h["teach_gt"] = on(gui.add_dropdown("GT", ("GT 0",)), lambda v: setattr(view, "teach_gt", int(v.split()[1])))
        on(gui.add_slider("k (angles)", 1, 12, 1, view.teach_k), lambda v: setattr(view, "teach_k", int(v)))
        on(gui.add_slider("Anchor size (px)", 16, 128, 2, view.teach_size), lambda v: setattr(view, "teach_size", v))
        h["teach_step"] = gui.add_markdown("")

        def turn(delta: int) -> None:
            view.step = min(max(view.step + delta, 0), len(WALKTHROUGH) - 1)
            app.mark(cid)
        app.buttons(cid, gui.add_button_group("Walkthrough", ("◀ Back", "Next ▶")),
                    {"◀ Back": lambda _: turn(-1), "Next ▶": lambda _: turn(1)})
        h["teach_text"] = gui.add_markdown("")

    def draw(self, tab: Tab, frame: Frame) -> None:
        """The teaching panel's numbers and overlays for the tab's chosen GT (library calls only)."""
        view, h, session = tab.view, tab.handles, self.app.session
        s, entry, matrix = frame.scored, frame.entry, frame.matrix
        title, text, page_layers = WALKTHROUGH[view.step]
        h["teach_step"].content = f"**{title}** ({view.step + 1}/{len(WALKTHROUGH)})\n\n{text}"
        gts = warp_grasps(entry.pos, matrix) if entry.pos is not None else np.zeros((0, 5))
        names = tuple(f"GT {i}" for i in range(len(gts))) or ("GT 0",)
        if h["teach_gt"].options != names:
            h["teach_gt"].options = names  # viser may move the value: reconcile with the control
            tab.put.pop("teach_gt", None)
        gt = min(max(view.teach_gt, 0), len(names) - 1)  # read once: an event may choose another meanwhile
        tab.show("teach_gt", names[gt])
        layers = {name: np.zeros((0, 5)) for name in TEACH}
        if view.tab != "Teach":  # the matching and mining below are not free: only on demand
            h["teach_text"].content = ""
        elif not view.teach:
            h["teach_text"].content = "Turn on *Teaching overlays* to explain a GT."
        elif len(gts) == 0:
            h["teach_text"].content = "This image has no labels to explain."
        else:
            grid, model = s.prediction.grid, session.detector.anchors
            stats, matches, config = matching_stats(gts, grid, view.teach_size, view.teach_k, model.stride)
            e = explain_gt(gts[gt], grid, config)
            paper, iou, iou_matches = iou_vs_paper(gts, grid, model)
            own = s.prediction.deltas is not None  # the embedded model's outputs (not another detector's)
            mined = mined_negatives(s.prediction.scores, s.matches) if own else np.zeros(0, int)
            lines = [e.text, "",
                     f"**Matching with k = {config.k}, {config.size:.0f} px**: {stats.positives} positive anchors of "
                     f"{stats.anchors} for {len(gts)} GTs — {stats.ratio:.0f} negatives per positive before mining, "
                     f"{stats.hard_negatives} hard negatives (3N) after."]
            model_anchor = int(s.landed[gt])
            if not own:
                lines += ["", "**Decoding and hard negatives** need the embedded model's outputs; the predictions "
                          "shown come from a predictions file, so only the anchors and the matching (the embedded "
                          "model's) are drawn here."]
            elif model_anchor != -1:
                p = s.prediction
                decoded, steps = decode_steps(warp_grasps(p.anchors[[model_anchor]], matrix)[0], p.deltas[model_anchor], model.k)
                lines += ["", f"**Decoding** anchor {model_anchor} with the network's offsets "
                          f"(score {p.scores[model_anchor]:.3f}):", steps]
                layers["decoded"] = p.grasps[[model_anchor]]
            if own:
                lines += ["", f"**Hard negatives** of the current model on this image: {len(mined)} anchors, top scores "
                          + ", ".join(f"{s.prediction.scores[i]:.2f}" for i in mined[:5])]
            lines += ["", iou_text(paper, iou, s.landed == UNMATCHED, model.size)]
            h["teach_text"].content = "\n".join(lines)
            stride, cols = config.stride, grid[1]
            col, row = e.cell % cols, e.cell // cols
            layers["cell"] = to_image(np.array([[(col + 0.5) * stride, (row + 0.5) * stride, stride, stride, 0.0]]), matrix)
            layers["anchors"] = to_image(e.anchors, matrix)
            if e.anchor != -1:
                layers["matched"] = to_image(config.anchors(grid)[[e.anchor]].double().numpy(), matrix)
            layers["gt"] = entry.pos[[gt]]
            layers["mined"] = s.anchors[mined]
            horizontal = AnchorConfig(stride=model.stride, size=model.size, angles=(0.0,)).anchors(grid).double().numpy()
            layers["iou"] = to_image(horizontal[iou_matches != -1], matrix)
        shown = set(TEACH) if view.teach_all else set(page_layers)
        for name, grasps in layers.items():
            _, colour, width = TEACH[name]
            tab.overlays.rects(f"/overlay/teach/{name}", grasps, colour, name in shown and len(grasps) > 0, width)
