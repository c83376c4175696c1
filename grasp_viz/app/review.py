"""The Review panel: a queue of confident predictions that no label covers (likely missing
labels), across every scored image, best first; Confirm makes the one shown a label, Reject
remembers it as no grasp."""

from __future__ import annotations

from grasp_viz.app.panel import Panel, Tab
from grasp_viz.cornell import CornellFormatError
from grasp_viz.view import review_queue


class ReviewPanel(Panel):
    def build(self, tab: Tab) -> None:
        app, gui, cid = self.app, tab.client.gui, tab.id
        if app.session.labels is None:
            return
        with gui.add_folder("Review", expand_by_default=False):
            tab.handles["review"] = gui.add_markdown("**Review queue**: confident predictions that no label covers.")
            app.buttons(cid, gui.add_button_group("Review", ("Next", "Confirm (C)", "Reject (X)")),
                        {"Next": self.next, "Confirm (C)": self.confirm, "Reject (X)": self.reject})
        app.command(cid, "Confirm reviewed prediction", "C", None, self.confirm)
        app.command(cid, "Reject reviewed prediction", "X", None, self.reject)

    def queue(self, tab: Tab):
        session = self.app.session
        scored = self.app.scored()
        labelled = {id: session.entry(id).pos for id in scored}
        rejected = {}
        for id in scored:
            try:
                rejected[id] = session.labels.rejected(id)
            except CornellFormatError:  # read-only image: nothing to review there
                labelled.pop(id)
        return review_queue(scored, labelled, rejected, tab.view.score_threshold)

    def next(self, client_id: int) -> None:
        """Show the highest-scoring prediction that no label covers, across the scored images."""
        tab = self.app.tabs.get(client_id)
        if tab is None or self.app.session.labels is None:
            return
        queue = self.queue(tab)
        tab.handles["review"].content = (f"**Review queue**: {len(queue)} candidates (score ≥ {tab.view.score_threshold:.2f})"
                                         + (f"; showing {queue[0][0]}, score {queue[0][2]:.3f}" if queue else ""))
        tab.reviewing = (queue[0][0], self.app.session.model, queue[0][1]) if queue else None
        if queue:
            id, anchor, _ = queue[0]
            self.app.browse.show(client_id, id)
            tab.view.selected = ("pred", anchor)
        self.app.mark(client_id)

    def confirm(self, client_id: int) -> None:
        """The reviewed prediction becomes a label; then on to the next one."""
        tab = self.app.tabs[client_id]
        if tab.reviewing is None:
            return
        self.app.edit.accept_prediction(client_id, *tab.reviewing)
        self.next(client_id)

    def reject(self, client_id: int) -> None:
        """The reviewed prediction is remembered as no grasp and not shown again."""
        tab, session = self.app.tabs[client_id], self.app.session
        if tab.reviewing is None:
            return
        id, model, anchor = tab.reviewing
        if model == session.model:
            grasp = session.scored(id).prediction.grasps[anchor]
            self.app.edit.apply(client_id, lambda store, id: store.reject(id, grasp), id)
        self.next(client_id)
