"""The comparison panel (``serve --compare CHECKPOINT_OR_PREDICTIONS``): model B beside the
shown model A on every image. B's top-1 is drawn over A's; the filters "fixed by B",
"broken by B" and "both wrong" list the paired images (``view.filtered_ids``); the folder
gives Tables I and II of both with B − A and the sign test of each cell (``compare.markdown``).

B is a second ``Session`` on the same images and labels (``session.second_model``): the
background scorer scores it after A, so B's network never runs in a callback or a render.
"""

from __future__ import annotations

import numpy as np

from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.compare import markdown
from grasp_viz.session import compare_sessions
from grasp_viz.view import COMPARE_STYLES, legend_html


class ComparePanel(Panel):
    def build(self, tab: Tab) -> None:
        b = self.app.compare
        if b is None:
            return
        gui, h = tab.client.gui, tab.handles
        with gui.add_folder("Compare A / B", expand_by_default=False):
            h["compare_legend"] = gui.add_html(legend_html(COMPARE_STYLES))
            h["compare"] = gui.add_markdown("")

    def draw(self, tab: Tab, frame: Frame) -> None:
        app, b, view = self.app, self.app.compare, tab.view
        if b is None:
            return
        result = b.result(frame.id) if b.predicted(frame.id) else None  # scored by the background scorer
        shown = result is not None and result.top1 is not None and "predictions" in view.layers
        correct = shown and result.correct(view.jaccard_threshold, view.angle_threshold)
        for style, on in (("top1_b_ok", shown and correct), ("top1_b_wrong", shown and not correct)):
            _, colour, width = COMPARE_STYLES[style]
            tab.overlays.rects(f"/overlay/{style}", result.top1[None] if on else np.zeros((0, 5)), colour, on, width)
        comparison = compare_sessions(app.session, b)
        tab.handles["compare"].content = markdown(comparison, app.session.model, b.model, view.jaccard_threshold,
                                                  view.angle_threshold)
