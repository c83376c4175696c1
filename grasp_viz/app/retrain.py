"""The Retrain panel: fine-tune the current model on the corrected labels in a child process
(``grasp_viz.retrain``), follow it (progress, loss), make its model current with its before /
after on held-out images, and switch between the models of this session."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import viser.uplot

from grasp_viz.app.panel import Panel, Tab, os_reason
from grasp_viz.detector import Detector, checkpoint_dict
from grasp_viz.retrain import Comparison, Retrainer, before_after
from grasp_viz.view import VERMILLION, retrain_progress


class RetrainPanel(Panel):
    def __init__(self, app):
        super().__init__(app)
        session = app.session
        # Retraining improves the embedded model, not another detector's predictions file.
        self.retrainer = Retrainer(session.labels.dataset.root, session.labels) \
            if session.labels and session.external is None else None
        self.models = {session.model: session.detector}  # the model menu: name -> the loaded model
        self.comparison: Comparison | None = None  # the last retrain's before / after
        self.started: float | None = None  # time.monotonic() when the running retrain started

    def build(self, tab: Tab) -> None:
        if self.retrainer is None:
            return
        app, gui, h, cid = self.app, tab.client.gui, tab.handles, tab.id
        with gui.add_folder("Retrain the model", expand_by_default=False):
            app.buttons(cid, gui.add_button_group("Fine-tune", ("Retrain", "Stop")),
                        {"Retrain": self.start, "Stop": self.stop})
            h["progress"] = gui.add_progress_bar(0.0)
            h["steps"] = gui.add_markdown("")
            h["loss"] = gui.add_uplot((np.zeros(2), np.zeros(2)), (viser.uplot.Series(label="iteration"),
                                      viser.uplot.Series(label="loss", stroke=f"rgb{VERMILLION}", width=2)),
                                      title="Retrain loss", aspect=2.0, scales={"x": {"time": False}},
                                      axes=({"label": "iteration"}, {"label": "loss"}))
            h["retrain"] = gui.add_markdown("Fine-tunes the current model on the corrected labels "
                                            f"({self.retrainer.iterations} iterations, in a separate process).")
            h["model"] = app.control(cid, gui.add_dropdown("Model", tuple(self.models), initial_value=app.session.model),
                                     lambda v: self.switch_model(v))
            h["compare"] = gui.add_markdown("")
            h["fixed"] = app.control(cid, gui.add_dropdown("Go to a fixed / broken image", ("-",)),
                                     lambda v: v != "-" and app.browse.show(cid, v.split()[-1]))

    def start(self, client_id: int) -> None:
        session = self.app.session
        path = session.detector.meta.get("path")
        try:
            if path is None:  # a model that was never saved (e.g. in tests): save it to start from
                path = self.retrainer.models_dir / "initial.pt"
                path.parent.mkdir(parents=True, exist_ok=True)
                torch.save(checkpoint_dict(session.detector.model, session.detector.anchors), path)
                session.detector.meta["path"] = str(path)
            self.retrainer.start(Path(path))
            self.started = time.monotonic()
        except RuntimeError as error:
            self.app.tell(client_id, "Not started", str(error), error=False)
        except OSError as error:
            self.app.tell(client_id, "Not started", os_reason(error))

    def stop(self, client_id: int) -> None:
        self.retrainer.stop()

    def switch_model(self, name: str) -> None:
        """Make an earlier (or the shipped) model current for every tab."""
        if name != self.app.session.model and name in self.models:
            self.set_model(self.models[name], name)

    def set_model(self, detector: Detector, name: str) -> None:
        """A new current model (added to the model menu): every figure, filter and queue is
        scored again for it."""
        app = self.app
        self.models.setdefault(name, detector)
        app.session.set_detector(detector, name)
        for tab in list(app.tabs.values()):
            tab.reviewing = None
            if tab.view.selected is not None and tab.view.selected[0] == "pred":
                tab.view.selected = None  # an anchor of the old model's predictions
            if "model" in tab.handles:
                tab.handles["model"].options = tuple(self.models)
                tab.handles["model"].value = name
        app.rescore.set()
        app.mark()

    def watch(self) -> None:
        """Background: follow a running retrain; on success make its model current."""
        reported = "idle"
        while not self.app.stopped.wait(0.5):
            if self.retrainer is None:
                return
            try:
                reported = self._report(reported)
            except Exception as error:  # never die: the next poll may work
                self.app.failed(None, "following the retrain", error)
                reported = self.retrainer.status.state

    def _report(self, reported: str) -> str:
        status = self.retrainer.poll()
        tabs = list(self.app.tabs.values())
        for tab in tabs:
            if "progress" in tab.handles:
                tab.handles["progress"].value = 100.0 * status.step / status.total
                if status.state == "running" and self.started is not None:
                    tab.handles["steps"].content = retrain_progress(status.step, status.total,
                                                                    time.monotonic() - self.started)
                if status.losses:
                    tab.handles["loss"].data = (np.arange(1, len(status.losses) + 1, dtype=float), np.array(status.losses))
        if status.state == reported:
            return reported
        if status.state == "done":
            self._adopt(status.checkpoint)
        elif status.state in ("failed", "stopped"):
            for tab in tabs:
                tab.handles["retrain"].content = f"**Retrain {status.state}**: {status.message}"
            self.app.tell(None, f"Retrain {status.state}", status.message, error=status.state == "failed")
        return status.state

    def _adopt(self, checkpoint: Path) -> None:
        """A finished retrain's model becomes current, with its before / after on the images it
        held out."""
        session = self.app.session
        old = session.detector
        new = old.load_like(checkpoint)
        self.comparison = before_after(old, new, session.labels, new.meta.get("ids", {}).get("test", []),
                                       new.meta.get("config", {}).get("split", "image"))
        self.set_model(new, f"{checkpoint.parent.name} (retrained)")
        c = self.comparison
        for tab in list(self.app.tabs.values()):
            tab.handles["retrain"].content = f"**Retrained → {session.model}**, now the model of every tab."
            tab.handles["compare"].content = c.text()
            tab.handles["fixed"].options = ("-", *(f"fixed {i}" for i in c.fixed()), *(f"broken {i}" for i in c.broken()))
        self.app.tell(None, "Retrain done", f"{session.model} is the current model", error=False)
