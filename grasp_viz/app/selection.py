"""The selection: what a click on the image selects (a repeated click on the same spot cycles
through the rectangles under it), its highlight and its details, shown under the header on
every tab. A click on no rectangle chooses the feature-grid cell there instead."""

from __future__ import annotations

import numpy as np

from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.detector import input_transform
from grasp_viz.view import BLACK, SAME_SPOT, STYLES, cell_of_point, details, hits, next_hit


class SelectionPanel(Panel):
    tab = None  # above the tabs: the details stay in sight whatever the tab

    def build(self, tab: Tab) -> None:
        tab.handles["details"] = tab.client.gui.add_markdown(details(None, None, None))

    def click(self, client_id: int, pixel: np.ndarray) -> None:
        """Select a rectangle under the pixel -- the next one on a repeated click there -- or
        else choose the cell there."""
        tab, session = self.app.tabs[client_id], self.app.session
        if not np.isfinite(pixel).all():
            return
        view = tab.view
        repeat = view.last_click is not None and np.hypot(*(pixel - view.last_click)) <= SAME_SPOT
        view.last_click = (float(pixel[0]), float(pixel[1]))
        tab.under = hits(pixel, tab.drawn)
        view.selected = next_hit(tab.under, view.selected, repeat)
        if view.selected is not None and view.selected[0] == "gt_pos":  # the Teach tab explains the clicked GT
            view.teach_gt = list(tab.labels).index(view.selected[1])
        if view.selected is None and tab.shown is not None:
            s = session.cached(tab.shown[0])
            if s is not None:
                matrix = input_transform(session.image(tab.shown[0]).shape[:2], session.full_image)
                view.cell = cell_of_point(pixel, s.prediction.grid, matrix, session.detector.anchors.stride)
        self.app.mark(client_id)

    def draw(self, tab: Tab, frame: Frame) -> None:
        """The selected rectangle over a black halo (visible on white and dark alike), and its
        details: where it comes from, and its place among those under the click."""
        sel, p, entry = frame.selected, frame.scored.prediction, frame.entry
        selected, label, shown = np.zeros((0, 5)), None, sel
        if sel is not None:
            if sel[0] == "pred":
                selected = p.grasps[[sel[1]]]
            elif sel[0] == "gt_pos":
                label = tab.labels[sel[1]]
                selected, shown = label.grasp[None], ("gt_pos", list(tab.labels).index(sel[1]))
            else:
                selected = entry.neg[[sel[1]]]
        _, colour, width = STYLES["selected"]
        tab.overlays.rects("/overlay/selected_halo", selected, BLACK, len(selected) > 0, 2 * width, behind=True)
        tab.overlays.rects("/overlay/selected", selected, colour, len(selected) > 0, width)
        under = (tab.under.index(sel) + 1, len(tab.under)) if sel in tab.under else None
        tab.handles["details"].content = details(frame.scored, entry, shown, label, under)
