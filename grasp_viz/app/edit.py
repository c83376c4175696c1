"""The Labels panel: drawing a grasp (drag from jaw to jaw), dragging the handles of a
selected label, Delete, Accept (a prediction becomes a label), Accept all, Undo / Redo and
Export. Every change goes to the ``LabelStore`` (on disk) before the redraw; the dataset
itself is never changed."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np

from grasp_viz.app.panel import Frame, Panel, Tab, os_reason
from grasp_viz.app.scene import OVERLAY_Z, rectangle_segments
from grasp_viz.cornell import CornellFormatError
from grasp_viz.geometry import grasp_from_opening
from grasp_viz.labels import Conflict
from grasp_viz.view import HANDLES, STYLES, edit_grasp, handle_points, unlabelled_candidates

MIN_OPENING = 5.0  # px: a shorter drag is a slip, not a grasp
HANDLE_RADIUS = 4.0  # px
EXPORT_NAME = "grasp-viz-corrected-labels.zip"
HANDLE_COLOURS = {"p0": (255, 60, 60), "p1": (255, 60, 60), "centre": (255, 255, 255), "jaw": (60, 160, 255)}


class EditPanel(Panel):
    def build(self, tab: Tab) -> None:
        app, gui, view, h, cid = self.app, tab.client.gui, tab.view, tab.handles, tab.id
        store = app.session.labels
        with gui.add_folder("Labels", expand_by_default=False):
            if store is None:
                gui.add_markdown("Editing needs a labelled Cornell root (and `--labels DIR`).")
                return
            gui.add_markdown(f"Corrections are saved in `{store.directory}`; the dataset is never changed.")
            app.control(cid, gui.add_dropdown("Mode", ("inspect", "draw"), initial_value=view.mode),
                        lambda v: setattr(view, "mode", v))
            h["jaw"] = app.control(cid, gui.add_slider("Jaw size h (px)", 4.0, 80.0, 1.0, view.jaw),
                                   lambda v: setattr(view, "jaw", v))
            app.buttons(cid, gui.add_button_group("Edit", ("Delete", "Accept", "Undo", "Redo")),
                        {"Delete": self.delete, "Accept": self.accept, "Undo": self.undo, "Redo": self.redo})
            gui.add_button("Accept all above the score threshold").on_click(
                app.guarded(cid, "Accept all", lambda _: self.accept_all(cid)))
            gui.add_button("Export corrected set").on_click(app.guarded(cid, "Export", lambda _: self.export(cid)))
        for label, key, modifier, action in (("Delete selected label (Delete)", "delete", None, self.delete),
                                             ("Delete selected label (Backspace)", "backspace", None, self.delete),
                                             ("Accept selected prediction", "enter", None, self.accept),
                                             ("Undo", "Z", "cmd/ctrl", self.undo),
                                             ("Redo", "Z", "cmd/ctrl+shift", self.redo)):
            app.command(cid, label, key, modifier, action)

    # --- drawing a grasp -----------------------------------------------------------------

    def drag(self, client_id: int, phase: str, start: np.ndarray, end: np.ndarray) -> None:
        """Draw mode: press on one jaw (p0), drag to the other (p1); a preview follows in this tab."""
        tab = self.app.tabs.get(client_id)
        if tab is None or tab.view.mode != "draw" or self.app.session.labels is None:
            return
        if phase == "start" or tab.drag_start is None:
            tab.drag_start = start
        grasp = grasp_from_opening(tab.drag_start, end, tab.view.jaw)
        scene = tab.client.scene
        if phase != "end":
            if np.isfinite(grasp).all():
                scene.add_line_segments("/overlay/preview", rectangle_segments(grasp[None]), STYLES["corrected"][1],
                                        thickness=2.0, thickness_units="screen")
            return
        scene.remove_by_name("/overlay/preview")
        tab.drag_start = None
        if grasp[2] >= MIN_OPENING:  # False for NaN too; the store checks the rest
            self.apply(client_id, lambda store, id: store.add(id, grasp))

    # --- every change, and its undo step ---------------------------------------------------

    def apply(self, client_id: int, change, id: str | None = None, select: bool = False) -> bool:
        """Apply ``change(store, id) -> Change`` to the image on screen (or ``id``) and keep it
        as this tab's undo step; whether it was saved. Whatever stops it -- a label another
        tab changed meanwhile, an unreadable corrections file, a grasp the store refuses, a
        full disk -- is told to the tab; nothing saved before is touched. The tab's own edit
        ends its selection, or with ``select`` selects the label the change leaves last (the
        moved label, or an original's edited copy)."""
        app = self.app
        tab, store = app.tabs[client_id], app.session.labels
        if store is None or tab.shown is None:
            return False
        id = tab.shown[0] if id is None else id
        try:
            made = change(store, id)
        except OSError as error:
            app.tell(client_id, "Not saved", f"{os_reason(error)}. This edit is not saved; everything saved before is kept.")
            return False
        except (Conflict, CornellFormatError, ValueError) as error:
            app.tell(client_id, "Not saved", str(error))
            return False
        else:
            tab.view.selected = ("gt_pos", made.slots[-1][0]) if select else None
            tab.view.undo.setdefault(id, []).append(made)
            tab.view.redo.pop(id, None)
            return True
        finally:
            app.mark()  # every tab: one of them may show this image

    def selected_label(self, client_id: int):
        """The selected label as this tab last drew it, or ``None`` (told when it is gone)."""
        tab = self.app.tabs[client_id]
        sel = tab.view.selected
        if sel is None or sel[0] != "gt_pos":
            return None
        label = tab.labels.get(sel[1])
        if label is None:
            tab.view.selected = None
            self.app.tell(client_id, "Nothing selected", "the selected label is gone (removed in another tab or process)")
        return label

    def move_handle(self, client_id: int, handle: str, point: np.ndarray) -> None:
        """A handle of the selected label was dropped at ``point``: move / turn / resize it; it
        stays selected, for the next handle."""
        label = self.selected_label(client_id)
        if label is not None:
            self.apply(client_id, lambda store, id: store.replace(id, label, edit_grasp(label.grasp, handle, point)),
                       select=True)

    def delete(self, client_id: int) -> None:
        label = self.selected_label(client_id)
        if label is not None:
            self.apply(client_id, lambda store, id: store.remove(id, label))

    def accept(self, client_id: int) -> None:
        """The selected prediction becomes a label."""
        tab = self.app.tabs[client_id]
        sel = tab.view.selected
        if sel is not None and sel[0] == "pred" and tab.shown is not None:
            self.accept_prediction(client_id, tab.shown[0], tab.shown[1], sel[1])

    def accept_prediction(self, client_id: int, id: str, model: str, anchor: int) -> None:
        """Prediction ``anchor`` of image ``id`` by ``model`` becomes a label, with the model and
        its score; refused when the model changed since the tab showed it, and when a label
        already covers it by the rectangle metric at the tab's thresholds (a duplicate)."""
        session, view = self.app.session, self.app.tabs[client_id].view
        if model != session.model:
            self.app.tell(client_id, "Not accepted", f"that prediction was by {model}; the model is now "
                          f"{session.model}: select it again")
            return
        s, name = session.scored(id), self.model_name()
        p = s.prediction
        covers = np.nonzero((s.jaccard[anchor] > view.jaccard_threshold) & (s.angle[anchor] < view.angle_threshold))[0]
        if len(covers):
            g = int(covers[np.argmax(s.jaccard[anchor, covers])])
            self.app.tell(client_id, "Not accepted: already labelled",
                          f"GT positive {g} covers this prediction (Jaccard {s.jaccard[anchor, g]:.2f} > "
                          f"{view.jaccard_threshold:.2f}, angle difference {s.angle[anchor, g]:.1f}° < "
                          f"{view.angle_threshold:.0f}°): a second label would be a duplicate", error=False)
            return
        self.apply(client_id, lambda store, id: store.add(id, p.grasps[anchor], source="accepted", model=name,
                                                          score=float(p.scores[anchor])), id)

    def model_name(self) -> str:
        """Provenance of accepted predictions: the model and its checkpoint."""
        session = self.app.session
        return f"{session.model} {session.detector.meta.get('path', '')}".strip()

    def accept_all(self, client_id: int) -> None:
        """Accept every prediction above the tab's score threshold that no label covers yet."""
        tab, session = self.app.tabs[client_id], self.app.session
        if tab.shown is None or session.labels is None:
            return
        id = tab.shown[0]
        s = session.scored(id)
        picks = unlabelled_candidates(s, session.entry(id).pos, session.labels.rejected(id),
                                      tab.view.score_threshold, tab.view.jaccard_threshold, tab.view.angle_threshold,
                                      limit=None)
        where = f"score ≥ {tab.view.score_threshold:.2f}, that no label covers"
        if not len(picks):
            self.app.tell(client_id, "Nothing accepted", f"no prediction of {id} has {where}", error=False)
            return
        model = self.model_name()
        if self.apply(client_id, lambda store, id: store.add_many(id, s.prediction.grasps[picks],
                                                                  s.prediction.scores[picks], model)):
            self.app.tell(client_id, f"Accepted {len(picks)}", f"{len(picks)} prediction{'s' * (len(picks) != 1)} of "
                          f"{id} ({where}) became labels, in one undo step", error=False)

    def undo(self, client_id: int, redo: bool = False) -> None:
        """Take back this tab's last change of the image on screen -- only its own: where
        another tab has changed that label since, the undo is refused with a notice."""
        app = self.app
        tab, store = app.tabs[client_id], app.session.labels
        if store is None or tab.shown is None:
            return
        id = tab.shown[0]
        back, forth = (tab.view.redo, tab.view.undo) if redo else (tab.view.undo, tab.view.redo)
        if not back.get(id):
            return
        change = back[id].pop()
        word = "redone" if redo else "undone"
        try:
            inverse = store.undo(change)
        except Conflict as error:
            app.tell(client_id, f"Not {word}", f"{error}; this step is dropped, the other edit stays")
        except OSError as error:
            back[id].append(change)  # still valid: try again once the disk is fixed
            app.tell(client_id, f"Not {word}", os_reason(error))
        except CornellFormatError as error:
            back[id].append(change)
            app.tell(client_id, f"Not {word}", str(error))
        else:
            tab.view.selected = None
            forth.setdefault(id, []).append(inverse)
        app.mark()

    def redo(self, client_id: int) -> None:
        self.undo(client_id, redo=True)

    def export(self, client_id: int) -> None:
        """Write the corrected set as a Cornell root and send the browser one zip: the
        corrected cpos / cneg files and ``labels.json`` (every label with its provenance)."""
        store, tab = self.app.session.labels, self.app.tabs[client_id]
        try:
            out = store.export_cornell(store.directory / "export")
            buffer = io.BytesIO(store.export_zip())
            with zipfile.ZipFile(buffer, "a", zipfile.ZIP_DEFLATED) as archive:
                archive.writestr("labels.json", json.dumps(store.export_json(), indent=1))
        except OSError as error:
            self.app.tell(client_id, "Not exported", os_reason(error))
            return
        except (CornellFormatError, ValueError) as error:
            self.app.tell(client_id, "Not exported", str(error))
            return
        tab.client.send_file_download(EXPORT_NAME, buffer.getvalue())
        self.app.tell(client_id, "Exported", f"the corrected set is in {out} (a Cornell root); downloaded "
                      f"{EXPORT_NAME}: its cpos / cneg files and labels.json with every label's provenance", error=False)

    # --- drawing -------------------------------------------------------------------------

    def draw(self, tab: Tab, frame: Frame) -> None:
        """A new image's jaw size defaults to its median; the selected label gets its handles."""
        view, pos = tab.view, frame.entry.pos
        if frame.new_image and pos is not None and len(pos) and "jaw" in tab.handles:
            jaw = tab.handles["jaw"]
            view.jaw = float(min(max(round(np.median(pos[:, 3])), jaw.min), jaw.max))
            jaw.value = view.jaw
        sel = frame.selected  # the one render checked against tab.labels, not one selected since
        self.draw_handles(tab, tab.labels[sel[1]].grasp if sel is not None and sel[0] == "gt_pos" else None)

    def draw_handles(self, tab: Tab, grasp: np.ndarray | None) -> None:
        """Drag handles on a selected label: both jaws, the centre and the jaw size."""
        scene, cid = tab.client.scene, tab.id
        editable = grasp is not None and self.app.session.labels is not None
        for name, point in (handle_points(grasp) if editable else {n: None for n in HANDLES}).items():
            path = f"/overlay/handles/{name}"
            if point is None:
                tab.overlays.remove(path)
                continue
            if not tab.overlays.changed(path, (point,)):
                continue
            node = scene.add_icosphere(path, radius=HANDLE_RADIUS, color=HANDLE_COLOURS[name],
                                       position=(float(point[0]), float(point[1]), 2 * OVERLAY_Z))

            def dropped(event, name=name) -> None:  # a handle's drag wins over the image's
                if event.phase == "end":
                    self.move_handle(cid, name, np.asarray(event.end_position)[:2])
            node.on_drag("left")(self.app.guarded(cid, "moving a handle", dropped))
