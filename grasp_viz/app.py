"""`grasp-viz serve`: the browser tool on viser. It draws and routes events, nothing more.

World units are image pixels: the image lies in the plane z = 0 with pixel (u, v) at world
(u, v), seen from above by a near-orthographic camera (viser has no orthographic one).
Shared data (images, labels, the detector and its cached results) is one ``Session``; each
tab has its own ``View``, panel and scene. Callbacks only change a tab's ``View`` and mark
the tab dirty; one render thread does the inference (once per image and model) and the
drawing, batched in ``client.atomic()``. A background thread scores every image with the
current model -- again after every retrain or model switch -- so that the failure filter,
the review queue and the dataset figures follow the model.

Every callback and every thread catches at its boundary: the traceback goes to the server
log, the tab concerned gets an error notification, and every other tab keeps working. Values
that no control offers (a hand-made websocket message) are refused, and so are websocket
connections from another site's page (``refuse_foreign_origins``).
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import torch
import viser
import viser.uplot

from grasp_viz.anchors import AnchorConfig
from grasp_viz.augment import invert, warp_grasps
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector, checkpoint_dict, input_transform
from grasp_viz.cornell import CornellFormatError
from grasp_viz.geometry import grasp_from_opening, grasps_to_corners
from grasp_viz.labels import Conflict
from grasp_viz.predictions import coverage, matched
from grasp_viz.retrain import Comparison, Retrainer, before_after
from grasp_viz.session import Scored, Session
from grasp_viz.teach import WALKTHROUGH, decode_steps, explain_gt, iou_vs_paper, matching_stats, mined_negatives
from grasp_viz.view import (FILTERS, LAYERS, SELECTED, TOP1, WRONG, View, cell_of_point, dataset_summary, details,
                            HANDLES, edit_grasp, filtered_ids, handle_points, hit_test, image_summary, review_queue,
                            shown_predictions, unlabelled_candidates)

CAMERA_DISTANCE = 1200.0  # px above the image; fov chosen so the image height fills the view
OVERLAY_Z = -1.0  # overlays float 1 px towards the camera, so they never z-fight the image
MIN_OPENING = 5.0  # px: a shorter drag is a slip, not a grasp
HANDLE_RADIUS = 4.0  # px
HANDLE_COLOURS = {"p0": (255, 60, 60), "p1": (255, 60, 60), "centre": (255, 255, 255), "jaw": (60, 160, 255)}
NEXT_KEY, PREVIOUS_KEY = "N", "P"  # not W/A/S/D/Q/E or the arrows: viser's camera uses those
log = logging.getLogger("grasp_viz")


def allowed(handle, value) -> bool:
    """Whether ``value`` is one a control can send: a dropdown's option, a slider's finite
    number within its range, a checkbox's bool. Other values come from no control."""
    if hasattr(handle, "options"):
        return value in handle.options
    if hasattr(handle, "min") and hasattr(handle, "max"):
        return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                and handle.min <= value <= handle.max)
    if isinstance(handle, viser.GuiCheckboxHandle):
        return isinstance(value, bool)
    return True


def same_origin(origin: str | None, host: str | None, bind_host: str) -> bool:
    """Whether a websocket handshake comes from the tool's own page.

    Browsers always send ``Origin``, and a page cannot forge it: it must name the address the
    browser reached the tool at (the ``Host`` header). That host must be an address, this
    machine's name or the one served on -- not an arbitrary domain, which a DNS-rebinding page
    could point at 127.0.0.1. A client without ``Origin`` is no web page (a script on this
    machine, which could read the labels folder anyway) and is let in."""
    if origin is None:
        return True
    if host is None:
        return False
    parts = urlsplit(origin)
    name = urlsplit(f"//{host}").hostname or ""
    local = {"localhost", bind_host.lower(), socket.gethostname().lower(), socket.getfqdn().lower()}
    try:
        socket.inet_pton(socket.AF_INET6 if ":" in name else socket.AF_INET, name)
        is_address = True
    except OSError:
        is_address = False
    return parts.scheme in ("http", "https") and parts.netloc.lower() == host.lower() and (is_address or name in local)


def refuse_foreign_origins(server: viser.ViserServer, bind_host: str) -> None:
    """Close every websocket whose ``Origin`` is not the tool's own page (``same_origin``),
    before any of its messages is read. viser 1.1 has no public hook for the handshake, so
    this reads its connection table; ``tests/test_app.py`` checks it with a raw client."""
    infra = server._websock_server

    async def check(connection) -> None:
        headers = infra._live_connections[connection.client_id].request.headers
        if not same_origin(headers.get("Origin"), headers.get("Host"), bind_host):
            log.warning("refused a websocket from origin %s (host %s)", headers.get("Origin"), headers.get("Host"))
            await infra._live_connections[connection.client_id].close(1008, "foreign origin")
    infra._client_connect_cb.insert(0, check)  # before viser registers the client


def os_reason(error: OSError) -> str:
    """An OS error as a user reads it: the reason and the file."""
    where = f" ({error.filename})" if error.filename else ""
    return f"{error.strerror or error}{where}"


def ray_to_pixel(origin, direction) -> np.ndarray | None:
    """Where a click ray meets the image plane z = 0, in pixels (``None`` if parallel)."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    if abs(d[2]) < 1e-9:
        return None
    return o[:2] + (-o[2] / d[2]) * d[:2]


def rectangle_segments(grasps: np.ndarray) -> np.ndarray:
    """``(N, 5)`` grasps -> ``(4N, 2, 3)`` line segments of their outlines at ``OVERLAY_Z``."""
    corners = grasps_to_corners(np.asarray(grasps, float).reshape(-1, 5))  # (N, 4, 2)
    ends = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)  # (N, 4, 2, 2)
    z = np.full(ends.shape[:-1] + (1,), OVERLAY_Z)
    return np.concatenate([ends, z], -1).reshape(-1, 2, 3).astype(np.float32)


def grid_segments(matrix: np.ndarray, grid: tuple[int, int], stride: int) -> np.ndarray:
    """The feature grid's cell borders, mapped from network-input to image pixels."""
    h, w = grid
    back = np.linalg.inv(np.vstack([matrix, [0, 0, 1]]))[:2]
    lines = [[(x * stride, 0), (x * stride, h * stride)] for x in range(w + 1)]
    lines += [[(0, y * stride), (w * stride, y * stride)] for y in range(h + 1)]
    pts = np.array(lines, float) @ back[:, :2].T + back[:, 2]  # (L, 2, 2)
    return np.concatenate([pts, np.full(pts.shape[:-1] + (1,), OVERLAY_Z)], -1).astype(np.float32)


@dataclass
class Tab:
    """One connected tab: its view state, its panel handles and what it shows now."""

    client: viser.ClientHandle
    view: View = field(default_factory=View)
    handles: dict = field(default_factory=dict)
    shown: tuple[str, str] | None = None  # (id, model name) on screen
    size: tuple[int, int] | None = None  # (H, W) of the image on screen, for the camera
    drawn: dict = field(default_factory=dict)  # kind -> (grasps, ids) drawn, for hit-testing
    labels: dict = field(default_factory=dict)  # uid -> Label as this tab last drew it: edits start from it
    revision: int = 0  # label revision of the image on screen
    drag_start: np.ndarray | None = None  # p0 of the grasp being drawn
    reviewing: tuple[str, str, int] | None = None  # (image id, model, anchor) at the head of the review queue
    error: str | None = None  # the last render error told to this tab (told once, not every frame)


class App:
    def __init__(self, server: viser.ViserServer, session: Session, host: str = "127.0.0.1"):
        self.server, self.session = server, session
        self.tabs: dict[int, Tab] = {}
        self.dirty: set[int] = set()
        self.wake = threading.Condition()
        self.stopped = threading.Event()
        self.rescore = threading.Event()  # set when the model changes: the scorer starts over
        refuse_foreign_origins(server, host)
        server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(40, 140, 90))
        server.gui.main_panel.dock_right()  # beside the image, not floating over it
        server.scene.world_axes.visible = False
        try:
            h, w = session.image(session.entries[0].id).shape[:2]
        except CornellFormatError:  # an unreadable first image: the camera of a Cornell image
            h, w = 480, 640
        camera = server.initial_camera  # every new tab starts looking down at the first image
        camera.up, camera.position, camera.look_at = (0.0, -1.0, 0.0), (w / 2, h / 2, -CAMERA_DISTANCE), (w / 2, h / 2, 0.0)
        camera.fov, camera.near, camera.far = float(2 * np.arctan(0.575 * h / CAMERA_DISTANCE)), 1.0, 10 * CAMERA_DISTANCE
        # Retraining improves the embedded model, not another detector's predictions file.
        self.retrainer = Retrainer(session.labels.dataset.root, session.labels) \
            if session.labels and session.external is None else None
        self.models = {session.model: session.detector}  # the model menu: name -> the loaded model
        self.comparison: Comparison | None = None  # the last retrain's before / after
        server.on_client_connect(self._connect)
        server.on_client_disconnect(lambda client: self.tabs.pop(client.client_id, None))

    # --- errors: caught at every boundary, logged, told to the tab concerned --------------

    def tell(self, client_id: int | None, title: str, body: str, error: bool = True) -> None:
        """A notification to one tab (all tabs for ``None``), red for errors."""
        tabs = list(self.tabs.values()) if client_id is None else [self.tabs[client_id]] if client_id in self.tabs else []
        for tab in tabs:
            try:
                tab.client.add_notification(title, body, color="red" if error else None, auto_close_seconds=8)
            except Exception:  # the tab is closing
                log.debug("notification to a closed tab", exc_info=True)

    def failed(self, client_id: int | None, what: str, error: BaseException) -> None:
        log.error("%s failed", what, exc_info=error)
        self.tell(client_id, f"Error: {what}", f"{type(error).__name__}: {error}. The traceback is in the server "
                  "log; other tabs and images are not affected.")

    def guarded(self, client_id: int, what: str, fn):
        """``fn`` as a callback that never raises into viser's thread pool."""
        def run(*args):
            try:
                fn(*args)
            except Exception as error:
                self.failed(client_id, what, error)
        return run

    # --- event routing: callbacks only touch View and mark the tab dirty -----------------

    def mark(self, client_id: int | None = None) -> None:
        with self.wake:
            self.dirty |= set(self.tabs) if client_id is None else {client_id}
            self.wake.notify_all()

    def _connect(self, client: viser.ClientHandle) -> None:
        tab = Tab(client)
        self.tabs[client.client_id] = tab
        try:
            client.scene.set_up_direction("-y")
            self._build_panel(tab)
        except Exception as error:
            self.failed(client.client_id, "building the panel", error)
        self.mark(client.client_id)

    def _control(self, client_id: int, handle, apply):
        """Route a control's changes to ``apply``; a value no control offers is refused and the
        control put back."""
        last = [handle.value]

        def changed(_event) -> None:
            value = handle.value
            if not allowed(handle, value):
                log.warning("refused %r for control %r", value, handle.label)
                handle.value = last[0]
                self.tell(client_id, "Refused", f"{value!r} is not a value of '{handle.label}'")
                return
            last[0] = value
            apply(value)
            self.mark(client_id)
        handle.on_update(self.guarded(client_id, f"'{handle.label}'", changed))
        return handle

    def _buttons(self, client_id: int, handle, actions: dict) -> None:
        """A button group whose labels name ``actions``, each called with the tab's id."""
        def clicked(event) -> None:
            if event.target.value not in actions:
                self.tell(client_id, "Refused", f"{event.target.value!r} is not a button of '{handle.label}'")
                return
            actions[event.target.value](client_id)
        handle.on_click(self.guarded(client_id, f"'{handle.label}'", clicked))

    def _command(self, client_id: int, label: str, key: str, modifier: str | None, action) -> None:
        """A hotkey (and command-palette entry) calling ``action`` with the tab's id."""
        gui = self.tabs[client_id].client.gui
        gui.add_command(label, hotkey=key, modifier=modifier).on_trigger(
            self.guarded(client_id, label, lambda _event: action(client_id)))

    def _build_panel(self, tab: Tab) -> None:
        gui, h = tab.client.gui, tab.handles
        cid = tab.client.client_id

        def on(handle, apply):
            return self._control(cid, handle, apply)

        h["position"] = gui.add_markdown("")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Browse"):
            self._build_browse_panel(tab, on)
        with tabs.add_tab("Teach"):
            self._build_teach_panel(tab, on)

    def _build_browse_panel(self, tab: Tab, on) -> None:
        """Navigation, layers, thresholds, details and the dataset figures."""
        gui, view, h = tab.client.gui, tab.view, tab.handles
        cid = tab.client.client_id
        with gui.add_folder("Browse"):
            self._buttons(cid, gui.add_button_group("Image", ("◀ previous (P)", "next (N) ▶")),
                          {"◀ previous (P)": lambda c: self.step(c, -1), "next (N) ▶": lambda c: self.step(c, 1)})
            h["jump"] = on(gui.add_text("Jump to id", ""), lambda v: self.jump(cid, v.strip()))
            on(gui.add_dropdown("Show", FILTERS, initial_value=view.filter), lambda v: self._set_filter(view, v))
            gui.add_button("Reset view").on_click(self.guarded(cid, "Reset view", lambda _: self.reset_camera(tab)))
        with gui.add_folder("Layers"):
            if self.session.external is not None:
                names = [e.image_path.name for e in self.session.entries]
                h["external"] = gui.add_markdown(f"**{self.session.model}**: {coverage(*matched(self.session.external, names, ''), len(names))}. "
                                 "The grid, anchor and matching layers are the embedded model's.")
            legend = "".join(
                f'<div style="font-size:12px"><span style="display:inline-block;width:12px;height:12px;margin-right:6px;'
                f'background:rgb{colour}"></span>{label}</div>' for label, colour in LAYERS.values())
            gui.add_html(legend + f'<div style="font-size:12px"><span style="display:inline-block;width:12px;height:12px;'
                                  f'margin-right:6px;background:rgb{WRONG}"></span>wrong prediction; '
                                  f'<span style="color:rgb{TOP1}">■</span> top-1</div>')
            for name, (label, _) in LAYERS.items():
                on(gui.add_checkbox(label, name in view.layers),
                   lambda v, name=name: view.layers.add(name) if v else view.layers.discard(name))
        with gui.add_folder("Predictions and metric"):
            on(gui.add_slider("Score ≥", 0.0, 1.0, 0.01, view.score_threshold), lambda v: setattr(view, "score_threshold", v))
            on(gui.add_slider("Top-K", 1, 2000, 1, view.top_k), lambda v: setattr(view, "top_k", int(v)))
            on(gui.add_slider("Jaccard >", 0.05, 0.75, 0.05, view.jaccard_threshold), lambda v: setattr(view, "jaccard_threshold", v))
            on(gui.add_slider("Angle < (deg)", 5.0, 45.0, 1.0, view.angle_threshold), lambda v: setattr(view, "angle_threshold", v))
        with gui.add_folder("Labels"):
            if self.session.labels is None:
                gui.add_markdown("Editing needs a labelled Cornell root (and `--labels DIR`).")
            else:
                gui.add_markdown(f"Corrections are saved in `{self.session.labels.directory}`; the dataset is never changed.")
                on(gui.add_dropdown("Mode", ("inspect", "draw"), initial_value=view.mode), lambda v: setattr(view, "mode", v))
                h["jaw"] = on(gui.add_slider("Jaw size h (px)", 4.0, 80.0, 1.0, view.jaw), lambda v: setattr(view, "jaw", v))
                self._buttons(cid, gui.add_button_group("Edit", ("Delete", "Accept", "Undo", "Redo")),
                              {"Delete": self.delete, "Accept": self.accept, "Undo": self.undo, "Redo": self.redo})
                gui.add_button("Accept all above the score threshold").on_click(
                    self.guarded(cid, "Accept all", lambda _: self.accept_all(cid)))
                gui.add_button("Export corrected set").on_click(self.guarded(cid, "Export", lambda _: self.export(cid)))
                h["review"] = gui.add_markdown("**Review queue**: confident predictions that no label covers.")
                self._buttons(cid, gui.add_button_group("Review", ("Next", "Confirm (C)", "Reject (X)")),
                              {"Next": self.review_next, "Confirm (C)": self.review_confirm, "Reject (X)": self.review_reject})
                for label, key, modifier, action in (("Delete selected label (Delete)", "delete", None, self.delete),
                                                     ("Delete selected label (Backspace)", "backspace", None, self.delete),
                                                     ("Accept selected prediction", "enter", None, self.accept),
                                                     ("Confirm reviewed prediction", "C", None, self.review_confirm),
                                                     ("Reject reviewed prediction", "X", None, self.review_reject),
                                                     ("Undo", "Z", "cmd/ctrl", self.undo),
                                                     ("Redo", "Z", "cmd/ctrl+shift", self.redo)):
                    self._command(cid, label, key, modifier, action)
        if self.retrainer is not None:
            with gui.add_folder("Retrain"):
                self._buttons(cid, gui.add_button_group("Fine-tune", ("Retrain", "Stop")),
                              {"Retrain": self.retrain, "Stop": self.stop_retrain})
                h["progress"] = gui.add_progress_bar(0.0)
                h["loss"] = gui.add_uplot((np.zeros(1), np.zeros(1)), (viser.uplot.Series(label="iteration"),
                                          viser.uplot.Series(label="loss", stroke="red", width=2)),
                                          title="Retrain loss", aspect=2.0)
                h["retrain"] = gui.add_markdown("Fine-tunes the current model on the corrected labels "
                                                f"({self.retrainer.iterations} iterations, in a separate process).")
                h["model"] = on(gui.add_dropdown("Model", tuple(self.models), initial_value=self.session.model),
                                lambda v: self.switch_model(v))
                h["compare"] = gui.add_markdown("")
                h["fixed"] = on(gui.add_dropdown("Go to a fixed / broken image", ("-",)),
                                lambda v: v != "-" and self.show(cid, v.split()[-1]))
        with gui.add_folder("Details"):
            h["details"] = gui.add_markdown("Click a rectangle to see its details.")
            h["image"] = gui.add_markdown("")
        with gui.add_folder("Dataset"):
            h["dataset"] = gui.add_markdown("")
            h["plot_jaccard"] = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (viser.uplot.Series(label="Jaccard threshold"),
                 viser.uplot.Series(label="top-1 accuracy %", stroke="green", width=2)),
                title="Accuracy vs Jaccard threshold", aspect=2.0)
            h["plot_scores"] = gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (viser.uplot.Series(label="score"), viser.uplot.Series(label="correct", stroke="green", width=2),
                 viser.uplot.Series(label="wrong", stroke="orange", width=2)),
                title="Top-1 scores: correct vs wrong", aspect=2.0)
        self._command(cid, "Next image", NEXT_KEY, None, lambda c: self.step(c, 1))
        self._command(cid, "Previous image", PREVIOUS_KEY, None, lambda c: self.step(c, -1))

    def _build_teach_panel(self, tab: Tab, on) -> None:
        """The teaching mode's controls: a GT, k and anchor size, and the walkthrough."""
        gui, view, h = tab.client.gui, tab.view, tab.handles
        on(gui.add_checkbox("Teaching overlays", view.teach), lambda v: setattr(view, "teach", v))
        h["teach_gt"] = on(gui.add_dropdown("GT", ("GT 0",)), lambda v: setattr(view, "teach_gt", int(v.split()[1])))
        on(gui.add_slider("k (angles)", 1, 12, 1, view.teach_k), lambda v: setattr(view, "teach_k", int(v)))
        on(gui.add_slider("Anchor size (px)", 16, 128, 2, view.teach_size), lambda v: setattr(view, "teach_size", v))
        h["teach_step"] = gui.add_markdown("")
        def turn(delta: int) -> None:
            view.step = min(max(view.step + delta, 0), len(WALKTHROUGH) - 1)
            self.mark(tab.client.client_id)
        self._buttons(tab.client.client_id, gui.add_button_group("Walkthrough", ("◀ Back", "Next ▶")),
                      {"◀ Back": lambda _: turn(-1), "Next ▶": lambda _: turn(1)})
        h["teach_text"] = gui.add_markdown("")

    def _set_filter(self, view: View, value: str) -> None:
        view.filter, view.index = value, 0

    def step(self, client_id: int, delta: int) -> None:
        tab = self.tabs[client_id]
        tab.view.index += delta
        tab.view.selected = None
        self.mark(client_id)

    def jump(self, client_id: int, image_id: str) -> None:
        tab = self.tabs[client_id]
        ids = filtered_ids(self.session.entries, self._scored(), tab.view)
        if image_id in ids:
            tab.view.index, tab.view.selected = ids.index(image_id), None
            self.mark(client_id)
        elif image_id:
            tab.client.add_notification("Unknown id", f"{image_id} is not in the current list", auto_close_seconds=4)

    def show(self, client_id: int, image_id: str) -> None:
        """Go to an image whatever the filter (it becomes "all")."""
        view = self.tabs[client_id].view
        view.filter, view.index, view.selected = "all", self.session.index_of[image_id], None
        self.mark(client_id)

    def click(self, client_id: int, pixel: np.ndarray) -> None:
        """Select the rectangle under the pixel, or else choose the cell there."""
        tab = self.tabs[client_id]
        if not np.isfinite(pixel).all():
            return
        hit = hit_test(pixel, tab.drawn)
        tab.view.selected = hit
        if hit is not None and hit[0] == "gt_pos":  # the teaching panel explains the clicked GT
            tab.view.teach_gt = list(tab.labels).index(hit[1])
        if hit is None and tab.shown is not None:
            s = self._scored().get(tab.shown[0])
            if s is not None:
                matrix = input_transform(self.session.image(tab.shown[0]).shape[:2], self.session.full_image)
                tab.view.cell = cell_of_point(pixel, s.prediction.grid, matrix, self.session.detector.anchors.stride)
        self.mark(client_id)

    # --- label editing: every change goes to the LabelStore (on disk) before the redraw ------

    def drag(self, client_id: int, phase: str, start: np.ndarray, end: np.ndarray) -> None:
        """Draw mode: press on one jaw (p0), drag to the other (p1); a preview follows in this tab."""
        tab = self.tabs.get(client_id)
        if tab is None or tab.view.mode != "draw" or self.session.labels is None:
            return
        if phase == "start" or tab.drag_start is None:
            tab.drag_start = start
        grasp = grasp_from_opening(tab.drag_start, end, tab.view.jaw)
        scene = tab.client.scene
        if phase != "end":
            if np.isfinite(grasp).all():
                scene.add_line_segments("/preview", rectangle_segments(grasp[None]), SELECTED, thickness=2.0,
                                        thickness_units="screen")
            return
        scene.remove_by_name("/preview")
        tab.drag_start = None
        if grasp[2] >= MIN_OPENING:  # False for NaN too; the store checks the rest
            self.edit(client_id, lambda store, id: store.add(id, grasp))

    def edit(self, client_id: int, change, id: str | None = None) -> None:
        """Apply ``change(store, id) -> Change`` to the image on screen (or ``id``) and keep it
        as this tab's undo step. Whatever stops it -- a label another tab changed meanwhile,
        an unreadable corrections file, a grasp the store refuses, a full disk -- is told to
        the tab; nothing saved before is touched."""
        tab, store = self.tabs[client_id], self.session.labels
        if store is None or tab.shown is None:
            return
        id = tab.shown[0] if id is None else id
        try:
            made = change(store, id)
        except OSError as error:
            self.tell(client_id, "Not saved", f"{os_reason(error)}. This edit is not saved; everything saved before is kept.")
        except (Conflict, CornellFormatError, ValueError) as error:
            self.tell(client_id, "Not saved", str(error))
        else:
            tab.view.selected = None  # this tab's own edit ends its selection, quietly
            tab.view.undo.setdefault(id, []).append(made)
            tab.view.redo.pop(id, None)
        finally:
            self.mark()  # every tab: one of them may show this image

    def _selected_label(self, client_id: int):
        """The selected label as this tab last drew it, or ``None`` (told when it is gone)."""
        tab = self.tabs[client_id]
        sel = tab.view.selected
        if sel is None or sel[0] != "gt_pos":
            return None
        label = tab.labels.get(sel[1])
        if label is None:
            tab.view.selected = None
            self.tell(client_id, "Nothing selected", "the selected label is gone (removed in another tab or process)")
        return label

    def move_handle(self, client_id: int, handle: str, point: np.ndarray) -> None:
        """A handle of the selected label was dropped at ``point``: move / turn / resize it."""
        label = self._selected_label(client_id)
        if label is not None:
            self.edit(client_id, lambda store, id: store.replace(id, label, edit_grasp(label.grasp, handle, point)))

    def delete(self, client_id: int) -> None:
        label = self._selected_label(client_id)
        if label is not None:
            self.edit(client_id, lambda store, id: store.remove(id, label))

    def accept(self, client_id: int) -> None:
        """The selected prediction becomes a label."""
        tab = self.tabs[client_id]
        sel = tab.view.selected
        if sel is not None and sel[0] == "pred" and tab.shown is not None:
            self._accept(client_id, tab.shown[0], tab.shown[1], sel[1])

    def _accept(self, client_id: int, id: str, model: str, anchor: int) -> None:
        """Prediction ``anchor`` of image ``id`` by ``model`` becomes a label, with the model and
        its score; refused when the model changed since the tab showed it."""
        if model != self.session.model:
            self.tell(client_id, "Not accepted", f"that prediction was by {model}; the model is now "
                      f"{self.session.model}: select it again")
            return
        p, name = self.session.scored(id).prediction, self._model_name()
        self.edit(client_id, lambda store, id: store.add(id, p.grasps[anchor], source="accepted", model=name,
                                                         score=float(p.scores[anchor])), id)

    def _model_name(self) -> str:
        """Provenance of accepted predictions: the model and its checkpoint."""
        return f"{self.session.model} {self.session.detector.meta.get('path', '')}".strip()

    def accept_all(self, client_id: int) -> None:
        """Accept every prediction above the tab's score threshold that no label covers yet."""
        tab = self.tabs[client_id]
        if tab.shown is None or self.session.labels is None:
            return
        id = tab.shown[0]
        s = self.session.scored(id)
        picks = unlabelled_candidates(s, self.session.entry(id).pos, self.session.labels.rejected(id),
                                      tab.view.score_threshold, tab.view.jaccard_threshold, tab.view.angle_threshold,
                                      limit=None)
        if len(picks):
            model = self._model_name()
            self.edit(client_id, lambda store, id: store.add_many(id, s.prediction.grasps[picks],
                                                                  s.prediction.scores[picks], model))

    def _review_head(self, tab: Tab):
        store = self.session.labels
        scored = self._scored()
        labelled = {id: self.session.entry(id).pos for id in scored}
        rejected = {}
        for id in scored:
            try:
                rejected[id] = store.rejected(id)
            except CornellFormatError:  # read-only image: nothing to review there
                labelled.pop(id)
        return review_queue(scored, labelled, rejected, tab.view.score_threshold)

    def review_next(self, client_id: int) -> None:
        """Show the highest-scoring prediction that no label covers, across the scored images."""
        tab = self.tabs.get(client_id)
        if tab is None or self.session.labels is None:
            return
        queue = self._review_head(tab)
        tab.handles["review"].content = (f"**Review queue**: {len(queue)} candidates (score ≥ {tab.view.score_threshold:.2f})"
                                         + (f"; showing {queue[0][0]}, score {queue[0][2]:.3f}" if queue else ""))
        tab.reviewing = (queue[0][0], self.session.model, queue[0][1]) if queue else None
        if queue:
            id, anchor, _ = queue[0]
            self.show(client_id, id)
            tab.view.selected = ("pred", anchor)
        self.mark(client_id)

    def review_confirm(self, client_id: int) -> None:
        """The reviewed prediction becomes a label; then on to the next one."""
        tab = self.tabs[client_id]
        if tab.reviewing is None:
            return
        self._accept(client_id, *tab.reviewing)
        self.review_next(client_id)

    def review_reject(self, client_id: int) -> None:
        """The reviewed prediction is remembered as no grasp and not shown again."""
        tab = self.tabs[client_id]
        if tab.reviewing is None:
            return
        id, model, anchor = tab.reviewing
        if model == self.session.model:
            grasp = self.session.scored(id).prediction.grasps[anchor]
            self.edit(client_id, lambda store, id: store.reject(id, grasp), id)
        self.review_next(client_id)

    def undo(self, client_id: int, redo: bool = False) -> None:
        """Take back this tab's last change of the image on screen -- only its own: where
        another tab has changed that label since, the undo is refused with a notice."""
        tab, store = self.tabs[client_id], self.session.labels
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
            self.tell(client_id, f"Not {word}", f"{error}; this step is dropped, the other edit stays")
        except OSError as error:
            back[id].append(change)  # still valid: try again once the disk is fixed
            self.tell(client_id, f"Not {word}", os_reason(error))
        except CornellFormatError as error:
            back[id].append(change)
            self.tell(client_id, f"Not {word}", str(error))
        else:
            tab.view.selected = None
            forth.setdefault(id, []).append(inverse)
        self.mark()

    def redo(self, client_id: int) -> None:
        self.undo(client_id, redo=True)

    def export(self, client_id: int) -> None:
        """Write the corrected set as a Cornell root and send its labels as JSON to the browser."""
        store, tab = self.session.labels, self.tabs[client_id]
        try:
            out = store.export_cornell(store.directory / "export")
            labels, archive = json.dumps(store.export_json(), indent=1).encode(), store.export_zip()
        except OSError as error:
            self.tell(client_id, "Not exported", os_reason(error))
            return
        except (CornellFormatError, ValueError) as error:
            self.tell(client_id, "Not exported", str(error))
            return
        tab.client.send_file_download("grasp-viz-labels.json", labels)
        tab.client.send_file_download("grasp-viz-corrected-labels.zip", archive)
        tab.client.add_notification("Exported", f"Cornell-format copy in {out}; labels downloaded as JSON and as "
                                    "Cornell files (zip)", auto_close_seconds=6)

    # --- retraining: a child process; the watch thread reports it to every tab -------------

    def retrain(self, client_id: int) -> None:
        path = self.session.detector.meta.get("path")
        try:
            if path is None:  # a model that was never saved (e.g. in tests): save it to start from
                path = self.retrainer.models_dir / "initial.pt"
                path.parent.mkdir(parents=True, exist_ok=True)
                torch.save(checkpoint_dict(self.session.detector.model, self.session.detector.anchors), path)
                self.session.detector.meta["path"] = str(path)
            self.retrainer.start(Path(path))
        except RuntimeError as error:
            self.tell(client_id, "Not started", str(error), error=False)
        except OSError as error:
            self.tell(client_id, "Not started", os_reason(error))

    def stop_retrain(self, client_id: int) -> None:
        self.retrainer.stop()

    def switch_model(self, name: str) -> None:
        """Make an earlier (or the shipped) model current for every tab."""
        if name != self.session.model and name in self.models:
            self._set_model(self.models[name], name)

    def _set_model(self, detector: Detector, name: str) -> None:
        """A new current model (added to the model menu): every figure, filter and queue is
        scored again for it."""
        self.models.setdefault(name, detector)
        self.session.set_detector(detector, name)
        for tab in list(self.tabs.values()):
            tab.reviewing = None
            if tab.view.selected is not None and tab.view.selected[0] == "pred":
                tab.view.selected = None  # an anchor of the old model's predictions
            if "model" in tab.handles:
                tab.handles["model"].options = tuple(self.models)
                tab.handles["model"].value = name
        self.rescore.set()
        self.mark()

    def watch(self) -> None:
        """Background: follow a running retrain; on success make its model current."""
        reported = "idle"
        while not self.stopped.wait(0.5):
            if self.retrainer is None:
                return
            try:
                reported = self._report_retrain(reported)
            except Exception as error:  # never die: the next poll may work
                self.failed(None, "following the retrain", error)
                reported = self.retrainer.status.state

    def _report_retrain(self, reported: str) -> str:
        status = self.retrainer.poll()
        for tab in list(self.tabs.values()):
            if "progress" in tab.handles:
                tab.handles["progress"].value = 100.0 * status.step / status.total
                if status.losses:
                    tab.handles["loss"].data = (np.arange(1, len(status.losses) + 1, dtype=float), np.array(status.losses))
        if status.state == reported:
            return reported
        if status.state == "done":
            self._adopt(status.checkpoint)
        elif status.state in ("failed", "stopped"):
            for tab in list(self.tabs.values()):
                tab.handles["retrain"].content = f"**Retrain {status.state}**: {status.message}"
            self.tell(None, f"Retrain {status.state}", status.message, error=status.state == "failed")
        return status.state

    def _adopt(self, checkpoint: Path) -> None:
        """A finished retrain's model becomes current, with its before / after on the images it
        held out."""
        old = self.session.detector
        new = Detector.load(checkpoint, str(next(old.model.parameters()).device))
        self.comparison = before_after(old, new, self.session.labels, new.meta.get("ids", {}).get("test", []),
                                       new.meta.get("config", {}).get("split", "image"))
        self._set_model(new, f"{checkpoint.parent.name} (retrained)")
        c = self.comparison
        for tab in list(self.tabs.values()):
            tab.handles["retrain"].content = f"**Retrained → {self.session.model}**, now the model of every tab."
            tab.handles["compare"].content = c.text()
            tab.handles["fixed"].options = ("-", *(f"fixed {i}" for i in c.fixed()), *(f"broken {i}" for i in c.broken()))
        self.tell(None, "Retrain done", f"{self.session.model} is the current model", error=False)

    def reset_camera(self, tab: Tab) -> None:
        """Look straight down at the whole image, its height filling the view."""
        if tab.size is None:
            return
        h, w = tab.size
        camera = tab.client.camera
        with tab.client.atomic():
            camera.up_direction = (0.0, -1.0, 0.0)
            camera.position = (w / 2, h / 2, -CAMERA_DISTANCE)
            camera.look_at = (w / 2, h / 2, 0.0)
            camera.fov = float(2 * np.arctan(0.575 * h / CAMERA_DISTANCE))
            camera.near, camera.far = 1.0, 10 * CAMERA_DISTANCE  # far > distance, or the page is blank

    # --- the render thread ---------------------------------------------------------------

    def _scored(self) -> dict[str, Scored]:
        return {e.id: s for e in self.session.entries if (s := self.session.cached(e.id)) is not None}

    def run(self) -> None:
        """Render dirty tabs until ``stop()``; call from a thread of its own (or the main one).
        A tab whose drawing fails is told so; the thread and every other tab go on."""
        while not self.stopped.is_set():
            with self.wake:
                self.wake.wait_for(lambda: self.dirty or self.stopped.is_set(), timeout=0.5)
                dirty, self.dirty = self.dirty, set()
            for client_id in dirty:
                tab = self.tabs.get(client_id)
                if tab is None:
                    continue
                try:
                    self.render(tab)
                    tab.error = None
                except Exception as error:
                    message = f"{type(error).__name__}: {error}"
                    log.error("drawing tab %s failed", client_id, exc_info=error)
                    tab.view.selected = None  # the likeliest cause; a stale one must not stick
                    if message != tab.error:  # once, not on every redraw
                        tab.error = message
                        self.tell(client_id, "Error: drawing", f"{message}. The traceback is in the server log; "
                                  "other tabs and images are not affected.")

    def score_all(self) -> None:
        """Background: score every image with the current model -- and again for each new
        model -- refreshing the figures as it goes. An image that cannot be scored is marked
        (``session.failed``) and skipped; this thread never dies. Between passes it redraws
        tabs whose image another process (a second ``serve`` on the same labels) changed."""
        while not self.stopped.is_set():
            self.rescore.clear()
            model, last, scored_any = self.session.model, time.monotonic(), False
            for entry in self.session.entries:
                if self.stopped.is_set() or self.rescore.is_set():
                    break
                if entry.id in self.session.failed or self.session.predicted(entry.id):
                    continue
                scored_any = True
                try:
                    self.session.scored(entry.id)
                except CornellFormatError:
                    pass  # the session remembers it as unreadable; the panel says so
                except Exception as error:
                    log.error("scoring %s with %s failed", entry.id, model, exc_info=error)
                    self.session.failed[entry.id] = f"cannot be scored: {type(error).__name__}: {error}"
                if time.monotonic() - last > 1.0:
                    self.mark()
                    last = time.monotonic()
            if scored_any:
                self.mark()
            for client_id, tab in list(self.tabs.items()):
                if tab.shown is not None and self.session.revision(tab.shown[0]) != tab.revision:
                    self.mark(client_id)
            self.rescore.wait(timeout=1.0)  # a model change starts the next pass at once

    def stop(self) -> None:
        self.stopped.set()
        self.rescore.set()
        with self.wake:
            self.wake.notify_all()

    def _header(self, position: str, scored: dict) -> str:
        """The header line: where the tab is, which model is shown and how far scoring is
        (counted from the same ``scored`` as the figures drawn with it)."""
        total, unreadable = len(self.session.entries), len(self.session.failed)
        scoring = f"scored {len(scored)} / {total} with {self.session.model}" + (f", {unreadable} unreadable" if unreadable else "")
        return f"{position}  ·  model **{self.session.model}**  ·  {scoring}"

    def _clear(self, tab: Tab) -> None:
        """Nothing on the image: no image, overlays or handles, so that no header is shown
        over a picture it does not describe."""
        scene = tab.client.scene
        for name in ("/image", "/overlay", "/teach", "/handles", "/preview"):
            scene.remove_by_name(name)
        tab.shown, tab.drawn, tab.labels = None, {}, {}

    def render(self, tab: Tab) -> None:
        view, client, session = tab.view, tab.client, self.session
        scored = self._scored()
        ids = filtered_ids(session.entries, scored, view)
        h = tab.handles
        if not ids:
            self._clear(tab)
            h["position"].content = self._header(f"**No image** under the filter '{view.filter}' yet", scored)
            return
        view.index %= len(ids)
        image_id = ids[view.index]
        position = f"**{view.index + 1} / {len(ids)}** — {image_id}"
        try:
            image = session.image(image_id)
            s = session.scored(image_id)  # inference on the first visit
        except CornellFormatError as error:
            self._clear(tab)
            h["position"].content = self._header(position, scored) + f"\n\n**This image cannot be shown**: {error}"
            return
        labels, read_only = session.labels_of(image_id)
        tab.labels = {label.uid: label for label in labels}
        tab.revision = session.revision(image_id)
        scored[image_id] = s
        entry = session.entry(image_id, labels)  # the same read as tab.labels: rows and uids agree
        sel = view.selected
        if sel is not None and sel[0] == "gt_pos" and sel[1] not in tab.labels:
            view.selected = None
            self.tell(tab.client.client_id, "Selection cleared", "the label you had selected was removed in "
                      "another tab or process", error=False)
        if sel is not None and sel[0] != "gt_pos" and sel[1] >= len(s.prediction.grasps if sel[0] == "pred" else entry.neg):
            view.selected = None
        with client.atomic():
            if tab.shown is None or tab.shown[0] != image_id:
                self._show_image(tab, image)
                if entry.pos is not None and len(entry.pos) and "jaw" in h:  # default: this image's median h
                    view.jaw = float(min(max(round(np.median(entry.pos[:, 3])), h["jaw"].min), h["jaw"].max))
                    h["jaw"].value = view.jaw
            tab.shown = (image_id, session.model)
            self._draw(tab, s, entry, image.shape[:2])
            notice = ""
            if read_only:
                notice = f"\n\n**Read-only**: {read_only}"
            h["position"].content = self._header(position, scored) + notice
            uids = list(tab.labels)
            shown_sel = view.selected if view.selected is None or view.selected[0] != "gt_pos" \
                else ("gt_pos", uids.index(view.selected[1]))
            h["details"].content = details(s, entry, shown_sel)
            h["image"].content = image_summary(s, entry, view)
            self._teach(tab, s, entry, image.shape[:2])
            text, plots = dataset_summary(session.entries, scored, view, len(session.failed))
            h["dataset"].content = text
            if plots:
                h["plot_jaccard"].data = plots["jaccard"]
                h["plot_scores"].data = plots["scores"]

    def _show_image(self, tab: Tab, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        # Centred at (W/2 - 0.5, H/2 - 0.5): pixel centres land on integer world coordinates.
        node = tab.client.scene.add_image("/image", image, w, h, position=(w / 2 - 0.5, h / 2 - 0.5, 0.0))
        client_id = tab.client.client_id

        def clicked(event) -> None:
            pixel = ray_to_pixel(event.ray_origin, event.ray_direction)
            if pixel is not None:
                self.click(client_id, pixel)

        def dragged(event) -> None:  # a plain drag on the image never orbits the camera
            self.drag(client_id, event.phase, np.asarray(event.start_position, float)[:2],
                      np.asarray(event.end_position, float)[:2])
        node.on_click(self.guarded(client_id, "a click on the image", clicked))
        node.on_drag("left")(self.guarded(client_id, "a drag on the image", dragged))

        if tab.size != (h, w):
            tab.size = (h, w)
            self.reset_camera(tab)

    def _teach(self, tab: Tab, s: Scored, entry, image_size) -> None:
        """The teaching panel's numbers and overlays for the tab's chosen GT (library calls only)."""
        view, h, scene = tab.view, tab.handles, tab.client.scene
        title, text = WALKTHROUGH[view.step]
        h["teach_step"].content = f"**{title}** ({view.step + 1}/{len(WALKTHROUGH)})\n\n{text}"
        matrix = input_transform(image_size, self.session.full_image)
        gts = warp_grasps(entry.pos, matrix) if entry.pos is not None else np.zeros((0, 5))
        names = tuple(f"GT {i}" for i in range(len(gts))) or ("GT 0",)
        if h["teach_gt"].options != names:
            h["teach_gt"].options = names
        if names[min(view.teach_gt, len(names) - 1)] != h["teach_gt"].value:
            h["teach_gt"].value = names[min(view.teach_gt, len(names) - 1)]
        layers = {name: np.zeros((0, 5)) for name in TEACH}
        if not view.teach:  # the matching and mining below are not free: only on demand
            h["teach_text"].content = "Turn on *Teaching overlays* to explain a GT."
        elif len(gts) == 0:
            h["teach_text"].content = "This image has no labels to explain."
        else:
            view.teach_gt = min(view.teach_gt, len(gts) - 1)
            grid, model = s.prediction.grid, self.session.detector.anchors
            stats, matches, config = matching_stats(gts, grid, view.teach_size, view.teach_k)
            e = explain_gt(gts[view.teach_gt], grid, config)
            paper, iou, iou_matches = iou_vs_paper(gts, grid, model)
            own = s.prediction.deltas is not None  # the embedded model's outputs (not another detector's)
            mined = mined_negatives(s.prediction.scores, s.matches) if own else np.zeros(0, int)
            lines = [e.text, "",
                     f"**Matching with k = {config.k}, {config.size:.0f} px**: {stats.positives} positive anchors of "
                     f"{stats.anchors} for {len(gts)} GTs — {stats.ratio:.0f} negatives per positive before mining, "
                     f"{stats.hard_negatives} hard negatives (3N) after."]
            model_anchor = int(s.landed[view.teach_gt])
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
            lines += ["", f"**IoU ≥ 0.5 with horizontal {model.size:.0f} px anchors** gives a positive to "
                      f"{int(iou.sum())} of {len(gts)} GTs ({_indices(iou)}); the paper's rule to {int(paper.sum())} "
                      f"({_indices(paper)}; the others share an anchor with a nearer GT). A thin grasp that is "
                      "turned overlaps no square anchor by half: only the angle-aware rule matches it."]
            h["teach_text"].content = "\n".join(lines)
            stride, cols = config.stride, grid[1]
            col, row = e.cell % cols, e.cell // cols
            layers["cell"] = _to_image(np.array([[(col + 0.5) * stride, (row + 0.5) * stride, stride, stride, 0.0]]), matrix)
            layers["anchors"] = _to_image(e.anchors, matrix)
            if e.anchor != -1:
                layers["matched"] = _to_image(config.anchors(grid)[[e.anchor]].double().numpy(), matrix)
            layers["gt"] = entry.pos[[view.teach_gt]]
            layers["mined"] = s.anchors[mined]
            horizontal = AnchorConfig(stride=model.stride, size=model.size, angles=(0.0,)).anchors(grid).double().numpy()
            layers["iou"] = _to_image(horizontal[iou_matches != -1], matrix)
        for name, grasps in layers.items():
            on = view.teach and len(grasps) > 0
            segments = rectangle_segments(grasps) if on else np.zeros((1, 2, 3), np.float32)
            scene.add_line_segments(f"/teach/{name}", segments, TEACH[name], thickness=3.0 if name != "mined" else 1.5,
                                    thickness_units="screen", visible=on)

    def _draw(self, tab: Tab, s: Scored, entry, image_size) -> None:
        """Every overlay of one tab, from its View; one line-segments node per colour."""
        view, scene, session = tab.view, tab.client.scene, self.session
        layers, p = view.layers, s.prediction
        stride = session.detector.anchors.stride
        matrix = input_transform(image_size, session.full_image)
        tab.drawn = {}

        def lines(name, segments, colour, visible=True, thickness=2.0):
            if len(segments) == 0:  # viser wants at least one segment; hide an empty layer
                segments, visible = np.zeros((1, 2, 3), np.float32), False
            scene.add_line_segments(f"/overlay/{name}", segments, colour, thickness=thickness,
                                    thickness_units="screen", visible=visible)

        def rects(name, grasps, colour, visible=True, thickness=2.0):
            lines(name, rectangle_segments(grasps) if visible else np.zeros((0, 2, 3)), colour, visible, thickness)

        labelled = entry.pos is not None
        for kind in ("gt_pos", "gt_neg"):
            grasps = (entry.pos if kind == "gt_pos" else entry.neg) if labelled else np.zeros((0, 5))
            on = kind in layers and labelled
            rects(kind, grasps, LAYERS[kind][1], on)
            if on:  # labels are known by uid, negatives by row
                tab.drawn[kind] = (grasps, np.array(list(tab.labels), dtype=object) if kind == "gt_pos"
                                   else np.arange(len(grasps)))
        h, w = p.grid
        crop = np.array([[(w * stride - 1) / 2, (h * stride - 1) / 2, w * stride, h * stride, 0.0]])
        rects("crop", _to_image(crop, matrix), LAYERS["crop"][1], "crop" in layers)
        lines("grid", grid_segments(matrix, p.grid, stride) if "grid" in layers else [], LAYERS["grid"][1],
              "grid" in layers, 1.0)
        rects("anchors", s.anchors, LAYERS["anchors"][1], "anchors" in layers, 1.0)
        k = session.detector.anchors.k
        cell = view.cell if view.cell is not None else (h // 2) * w + w // 2
        rects("cell_anchors", s.anchors[cell * k:(cell + 1) * k], LAYERS["cell_anchors"][1], "cell_anchors" in layers)
        positive = np.nonzero(s.matches >= 0)[0]
        rects("matched", s.anchors[positive], LAYERS["matched"][1], "matched" in layers and labelled, 3.0)
        links = np.zeros((0, 2, 3), np.float32)
        if "matched" in layers and labelled and len(positive):
            a, g = s.anchors[positive, :2], entry.pos[s.matches[positive], :2]
            links = np.stack([np.c_[a, np.full(len(a), OVERLAY_Z)], np.c_[g, np.full(len(g), OVERLAY_Z)]], 1)
        lines("links", links.astype(np.float32), LAYERS["matched"][1], len(links) > 0, 1.0)

        shown = shown_predictions(s, view) if "predictions" in layers else np.zeros(0, int)
        ok = s.correct(view.jaccard_threshold, view.angle_threshold)[shown] if labelled else np.zeros(len(shown), bool)
        rects("pred_ok", p.grasps[shown[ok]], LAYERS["predictions"][1], len(shown) > 0)
        rects("pred_wrong", p.grasps[shown[~ok]], WRONG if labelled else LAYERS["predictions"][1], len(shown) > 0)
        top1 = shown[:1] if len(shown) and shown[0] == s.top1 else shown[:0]
        rects("top1", p.grasps[top1], TOP1, len(top1) > 0, 4.0)
        if len(shown):
            tab.drawn["pred"] = (p.grasps[shown], shown)
        sel = view.selected
        selected = np.zeros((0, 5))
        if sel is not None:
            selected = (p.grasps[[sel[1]]] if sel[0] == "pred" else tab.labels[sel[1]].grasp[None] if sel[0] == "gt_pos"
                        else entry.neg[[sel[1]]])
        rects("selected", selected, SELECTED, len(selected) > 0, 5.0)
        self._draw_handles(tab, selected[0] if sel is not None and sel[0] == "gt_pos" else None)

    def _draw_handles(self, tab: Tab, grasp: np.ndarray | None) -> None:
        """Drag handles on a selected label: both jaws, the centre and the jaw size."""
        scene, cid = tab.client.scene, tab.client.client_id
        editable = grasp is not None and self.session.labels is not None
        for name, point in (handle_points(grasp) if editable else {n: None for n in HANDLES}).items():
            if point is None:
                scene.remove_by_name(f"/handles/{name}")
                continue
            node = scene.add_icosphere(f"/handles/{name}", radius=HANDLE_RADIUS, color=HANDLE_COLOURS[name],
                                       position=(float(point[0]), float(point[1]), 2 * OVERLAY_Z))

            def dropped(event, name=name) -> None:  # a handle's drag wins over the image's
                if event.phase == "end":
                    self.move_handle(cid, name, np.asarray(event.end_position)[:2])
            node.on_drag("left")(self.guarded(cid, "moving a handle", dropped))


TEACH = {"cell": (255, 230, 0), "anchors": (40, 80, 255), "matched": (0, 220, 255), "gt": (255, 255, 255),
         "mined": (255, 40, 40), "decoded": (255, 0, 255), "iou": (255, 150, 0)}


def _indices(mask: np.ndarray) -> str:
    return "GT " + ", ".join(str(i) for i in np.nonzero(mask)[0]) if mask.any() else "none"


def _to_image(grasps: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return warp_grasps(grasps, invert(matrix))


def serve(dataset, checkpoint=None, host: str = "127.0.0.1", port: int = 8080, full_image: bool = False,
          labels=None, predictions=None, ready: threading.Event | None = None,
          stop: threading.Event | None = None, device: str = "auto") -> None:
    """Run the tool until Ctrl-C / SIGTERM (or ``stop`` is set). A labelled Cornell root gets
    a label store in ``labels`` (default: ``labels.default_labels_dir``). With ``predictions``
    (a file as ``predict`` writes it) another detector's grasps are shown and scored."""
    import signal

    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore, default_labels_dir
    from grasp_viz.session import open_entries

    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():  # first: a stop during start-up is clean too
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    if not logging.getLogger().handlers:  # tracebacks of caught errors go to the server log (stderr)
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    entries = open_entries(dataset)
    store = None
    if entries[0].pos is not None:
        store = LabelStore(labels or default_labels_dir(dataset), open_cornell(dataset))
        print(f"label corrections go to {store.directory}")
    detector = Detector.load(checkpoint, device)
    name = "shipped" if checkpoint is None or Path(checkpoint).resolve() == DEFAULT_CHECKPOINT.resolve() \
        else Path(checkpoint).name
    external = None
    if predictions is not None:
        from grasp_viz.predictions import load_predictions

        external = load_predictions(predictions)
        print(coverage(*matched(external, [e.image_path.name for e in entries], predictions), len(entries)))
        name = f"predictions {Path(predictions).name}"
    session = Session(entries, detector, full_image=full_image, labels=store, model=name, predictions=external)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    real = server.get_port()
    if real != port:
        print(f"port {port} is busy: viser moved to {real}")
    print(f"grasp-viz serving {len(session.entries)} images from {dataset} at http://{host}:{real}", flush=True)
    app = App(server, session, host)
    threads = [threading.Thread(target=app.run, name="render", daemon=True),
               threading.Thread(target=app.score_all, name="score-all", daemon=True),
               threading.Thread(target=app.watch, name="retrain-watch", daemon=True)]
    for t in threads:
        t.start()
    if ready is not None:
        ready.set()
    stop.wait()
    app.stop()
    for t in threads:  # an interpreter exiting under a running inference aborts (SIGABRT)
        t.join(30)
    server.stop()
    print("grasp-viz stopped", flush=True)
