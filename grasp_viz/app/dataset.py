"""The Dataset panel: Tables I and II at the tab's thresholds over every scored image, and
two figures (accuracy against the Jaccard threshold; top-1 scores, correct vs wrong)."""

from __future__ import annotations

import numpy as np
import viser.uplot

from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.view import BLUISH_GREEN, ORANGE, SCORE_BINS, SKY_BLUE, bar_outline, dataset_summary

NUMERIC_X = {"x": {"time": False}}  # uPlot reads x as UNIX time unless told otherwise


class DatasetPanel(Panel):
    def build(self, tab: Tab) -> None:
        gui, h = tab.client.gui, tab.handles
        with gui.add_folder("Dataset", expand_by_default=False):
            h["dataset"] = gui.add_markdown("")
            h["plot_jaccard"] = gui.add_uplot(
                (np.zeros(2), np.zeros(2)),
                (viser.uplot.Series(label="Jaccard threshold"),
                 viser.uplot.Series(label="top-1 accuracy %", stroke=f"rgb{BLUISH_GREEN}", width=2)),
                title="Accuracy vs Jaccard threshold", aspect=2.0, scales=NUMERIC_X,
                axes=({"label": "Jaccard threshold"}, {"label": "top-1 accuracy (%)"}))
            # Bars drawn as their outlines, filled: viser's uPlot takes no JavaScript, so no
            # uPlot.paths.bars builder (its Series "paths" is typed Never).
            h["plot_scores"] = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2)),
                (viser.uplot.Series(label="top-1 score"),
                 viser.uplot.Series(label="correct", stroke=f"rgb{SKY_BLUE}", fill=f"rgba{(*SKY_BLUE, 0.35)}", width=1),
                 viser.uplot.Series(label="wrong", stroke=f"rgb{ORANGE}", fill=f"rgba{(*ORANGE, 0.35)}", width=1)),
                title="Top-1 scores: correct vs wrong", aspect=2.0, scales=NUMERIC_X,
                axes=({"label": "top-1 score"}, {"label": "images"}))

    def draw(self, tab: Tab, frame: Frame) -> None:
        session, h = self.app.session, tab.handles
        text, plots = dataset_summary(session.entries, frame.figures, tab.view, len(session.failed))
        h["dataset"].content = text
        if plots:
            h["plot_jaccard"].data = plots["jaccard"]
            _, correct, wrong = plots["scores"]
            x, correct = bar_outline(SCORE_BINS, correct)
            h["plot_scores"].data = (x, correct, bar_outline(SCORE_BINS, wrong)[1])
