"""The app's wiring: tabs, errors, event routing, the render loop and the background scorer.
What each control does lives in its panel's module (``selection``, ``browse``, ``edit``,
``review``, ``retrain``, ``dataset``, ``teach``); this module only connects them.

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

import logging
import math
import socket
import threading
import time
from urllib.parse import urlsplit

import numpy as np
import viser

from grasp_viz.app.browse import BrowsePanel
from grasp_viz.app.compare import ComparePanel
from grasp_viz.app.dataset import DatasetPanel
from grasp_viz.app.edit import EditPanel
from grasp_viz.app.gallery import GalleryPanel
from grasp_viz.app.panel import Frame, Tab
from grasp_viz.app.retrain import RetrainPanel
from grasp_viz.app.review import ReviewPanel
from grasp_viz.app.scene import CAMERA_DISTANCE, look_down, ray_to_pixel
from grasp_viz.app.selection import SelectionPanel
from grasp_viz.app.teach import TeachPanel
from grasp_viz.cornell import CornellFormatError
from grasp_viz.detector import input_transform
from grasp_viz.compare import Comparison
from grasp_viz.session import Scored, Session, compare_sessions
from grasp_viz.view import COMPARE_FILTERS, filtered_ids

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


class App:
    def __init__(self, server: viser.ViserServer, session: Session, host: str = "127.0.0.1",
                 compare: Session | None = None):
        self.server, self.session = server, session
        self.compare = compare  # model B beside the shown model (serve --compare), scored after it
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
        self.browse, self.selection, self.edit = BrowsePanel(self), SelectionPanel(self), EditPanel(self)
        self.review, self.retrain, self.gallery = ReviewPanel(self), RetrainPanel(self), GalleryPanel(self)
        # Every panel, in the order of its folders and of its drawing (the selection's highlight
        # over the browse overlays); a new panel is its module and one entry here.
        self.panels = (self.browse, self.selection, self.edit, self.review, self.retrain, DatasetPanel(self),
                       ComparePanel(self), TeachPanel(self), self.gallery)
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
            self.build_panel(tab)
        except Exception as error:
            self.failed(client.client_id, "building the panel", error)
        self.mark(client.client_id)

    def build_panel(self, tab: Tab) -> None:
        """The header and the panels shown on every tab (the selection's details), then a
        switch between the tabs (Browse, Teach) and each tab's panels. The switch is ours, not
        viser's tab group, whose active tab the server never learns: the Teach overlays must
        go when the user leaves the Teach tab."""
        gui = tab.client.gui
        tab.handles["position"] = gui.add_markdown("")
        for panel in self.panels:
            if panel.tab is None:
                panel.build(tab)
        names = tuple(dict.fromkeys(panel.tab for panel in self.panels if panel.tab is not None))
        self.buttons(tab.id, gui.add_button_group("Tab", names),
                     {name: lambda cid, name=name: self.show_tab(cid, name) for name in names})
        for name in names:
            tab.handles[f"tab {name}"] = gui.add_folder(None, visible=name == tab.view.tab)
        for panel in self.panels:
            if panel.tab is not None:
                with tab.handles[f"tab {panel.tab}"]:
                    panel.build(tab)

    def show_tab(self, client_id: int, name: str) -> None:
        tab = self.tabs[client_id]
        tab.view.tab = name
        for handle_name, folder in tab.handles.items():
            if handle_name.startswith("tab "):
                folder.visible = handle_name == f"tab {name}"
        self.mark(client_id)

    def control(self, client_id: int, handle, apply):
        """Route a control's changes to ``apply``; a value no control offers is refused and the
        control put back."""
        last = [handle.value]

        def changed(_event) -> None:
            tab = self.tabs.get(client_id)
            if tab is None:
                return
            with tab.controls:  # read and apply under one lock: a later value is never overtaken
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

    def buttons(self, client_id: int, handle, actions: dict) -> None:
        """A button group whose labels name ``actions``, each called with the tab's id."""
        def clicked(event) -> None:
            if event.target.value not in actions:
                self.tell(client_id, "Refused", f"{event.target.value!r} is not a button of '{handle.label}'")
                return
            actions[event.target.value](client_id)
        handle.on_click(self.guarded(client_id, f"'{handle.label}'", clicked))

    def command(self, client_id: int, label: str, key: str, modifier: str | None, action) -> None:
        """A hotkey (and command-palette entry) calling ``action`` with the tab's id."""
        gui = self.tabs[client_id].client.gui
        gui.add_command(label, hotkey=key, modifier=modifier).on_trigger(
            self.guarded(client_id, label, lambda _event: action(client_id)))

    def reset_camera(self, tab: Tab) -> None:
        if tab.size is not None:
            look_down(tab.client, tab.size)

    # --- the render thread ---------------------------------------------------------------

    def scored(self) -> dict[str, Scored]:
        """Every image scored so far with the current model, every candidate of each (no
        network run; built again past the session's memory bound): what the review queue needs."""
        return {e.id: s for e in self.session.entries if (s := self.session.cached(e.id)) is not None}

    def comparison(self) -> Comparison | None:
        """Model A (shown) against B on the images both have scored; None without a B."""
        return None if self.compare is None else compare_sessions(self.session, self.compare)

    def shown_ids(self, view) -> list[str]:
        """The ids under a tab's filter (``view.filtered_ids``), from the top-1 of each image."""
        paired = view.filter in COMPARE_FILTERS
        return filtered_ids(self.session.entries, self.session.results(), view, self.comparison() if paired else None)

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
        model -- then with model B (``--compare``), refreshing the figures as it goes. An image
        that cannot be scored is marked (``session.failed``) and skipped; this thread never
        dies. Between passes it redraws tabs whose image another process (a second ``serve``
        on the same labels) changed."""
        while not self.stopped.is_set():
            self.rescore.clear()
            scored_any = any([self._score_pass(s) for s in (self.session, self.compare) if s is not None])
            if scored_any:
                self.mark()
            for client_id, tab in list(self.tabs.items()):
                if tab.shown is not None and self.session.revision(tab.shown[0]) != tab.revision:
                    self.mark(client_id)
            self.rescore.wait(timeout=1.0)  # a model change starts the next pass at once

    def _score_pass(self, session: Session) -> bool:
        """One pass of ``session``'s model over the images it has not scored, redrawing every
        second; whether it scored any. It stops early on a stop or a model change."""
        last, scored_any = time.monotonic(), False
        for entry in session.entries:
            if self.stopped.is_set() or self.rescore.is_set():
                break
            if entry.id in session.failed or session.predicted(entry.id):
                continue
            scored_any = True
            try:
                session.result(entry.id)  # the top-1 only: the full Scored is built on a visit
            except CornellFormatError:
                pass  # the session remembers it as unreadable; the panel says so
            except Exception as error:
                log.error("scoring %s with %s failed", entry.id, session.model, exc_info=error)
                session.failed[entry.id] = f"cannot be scored: {type(error).__name__}: {error}"
            if time.monotonic() - last > 1.0:
                self.mark()
                last = time.monotonic()
        return scored_any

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
        if self.compare is not None:
            scoring += f"  ·  B **{self.compare.model}**: scored {sum(self.compare.predicted(e.id) for e in self.compare.entries)} / {total}"
        return f"{position}  ·  model **{self.session.model}**  ·  {scoring}"

    def clear(self, tab: Tab) -> None:
        """Nothing on the image: no image and no overlay (every panel draws under /overlay),
        so that no header is shown over a picture it does not describe."""
        tab.client.scene.remove_by_name("/image")
        tab.overlays.clear()
        tab.shown, tab.drawn, tab.labels = None, {}, {}

    def render(self, tab: Tab) -> None:
        view, client, session = tab.view, tab.client, self.session
        if view.gallery and view.tab == self.gallery.tab:  # the page of thumbnails in place of the image
            self.gallery.render(tab)
            tab.handles["position"].content = self._header(f"**Gallery** — '{view.filter}'", session.results())
            return
        scored = session.results()  # the top-1 of every image scored so far: filters and figures
        ids = self.shown_ids(view)
        h = tab.handles
        if not ids:
            self.clear(tab)
            h["position"].content = self._header(f"**No image** under the filter '{view.filter}' yet", scored)
            return
        view.index %= len(ids)
        image_id = ids[view.index]
        position = f"**{view.index + 1} / {len(ids)}** — {image_id}"
        try:
            image = session.image(image_id)
            s = session.scored(image_id)  # inference on the first visit
        except CornellFormatError as error:
            self.clear(tab)
            h["position"].content = self._header(position, scored) + f"\n\n**This image cannot be shown**: {error}"
            return
        labels, read_only = session.labels_of(image_id)
        tab.labels = {label.uid: label for label in labels}
        tab.revision = session.revision(image_id)
        scored[image_id] = session.result(image_id)
        entry = session.entry(image_id, labels)  # the same read as tab.labels: rows and uids agree
        sel = view.selected  # read once: the frame draws this one, whatever an event selects meanwhile
        if sel is not None and sel[0] == "gt_pos" and sel[1] not in tab.labels:
            sel = view.selected = None
            self.tell(tab.id, "Selection cleared", "the label you had selected was removed in "
                      "another tab or process", error=False)
        if sel is not None and sel[0] != "gt_pos" and sel[1] >= len(s.prediction.grasps if sel[0] == "pred" else entry.neg):
            sel = view.selected = None
        with client.atomic():
            new = tab.shown is None or tab.shown[0] != image_id
            if new:
                self._show_image(tab, image)
            frame = Frame(image_id, position, s, entry, image.shape[:2],
                          input_transform(image.shape[:2], session.full_image), scored, new, sel)
            h["position"].content = self._header(position, scored) + (f"\n\n**Read-only**: {read_only}" if read_only else "")
            for panel in self.panels:
                panel.draw(tab, frame)
            tab.shown = (image_id, session.model)  # once every panel has drawn it

    def _show_image(self, tab: Tab, image: np.ndarray) -> None:
        """The image node; a click on it goes to the selection panel, a drag to the edit
        panel (drawing a grasp)."""
        h, w = image.shape[:2]
        # Centred at (W/2 - 0.5, H/2 - 0.5): pixel centres land on integer world coordinates.
        node = tab.client.scene.add_image("/image", image, w, h, position=(w / 2 - 0.5, h / 2 - 0.5, 0.0))
        client_id = tab.id

        def clicked(event) -> None:
            pixel = ray_to_pixel(event.ray_origin, event.ray_direction)
            if pixel is not None:
                self.selection.click(client_id, pixel)

        def dragged(event) -> None:  # a plain drag on the image never orbits the camera
            self.edit.drag(client_id, event.phase, np.asarray(event.start_position, float)[:2],
                           np.asarray(event.end_position, float)[:2])
        node.on_click(self.guarded(client_id, "a click on the image", clicked))
        node.on_drag("left")(self.guarded(client_id, "a drag on the image", dragged))

        if tab.size != (h, w):
            tab.size = (h, w)
            self.reset_camera(tab)
