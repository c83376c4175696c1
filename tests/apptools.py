"""What the app's tests share: the app's threads as ``serve`` runs them, an untrained detector,
tabs with and without a browser. Their fixtures (``browser``, ``told``, ``labelled``) are in
``conftest.py``."""

import contextlib
import shutil
import threading
import time

import torch
import viser

from grasp_viz.anchors import AnchorConfig
from grasp_viz.app import App
from grasp_viz.detector import Detector
from grasp_viz.network import FCGN

CHROMIUM = shutil.which("chromium")


def wait_for(condition, timeout=60.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def untrained_detector():
    torch.manual_seed(0)
    return Detector(FCGN().eval(), AnchorConfig(), {})


@contextlib.contextmanager
def browser_page(browser, app):
    """A page on the app, connected and rendered once."""
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"http://127.0.0.1:{app.server.get_port()}")
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60000)
    wait_for(lambda: any(t.shown for t in app.tabs.values()), what="the first render")
    yield page
    page.close()


@contextlib.contextmanager
def running(session, score=False, compare=None):
    """The app's threads as ``serve`` runs them (the background scorer only with ``score``;
    ``compare``: model B's session), stopped and joined at the end."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = App(server, session, compare=compare)
    threads = [threading.Thread(target=target, daemon=True)
               for target in (app.run, app.retrain.watch, *([app.score_all] if score else []))]
    for thread in threads:
        thread.start()
    try:
        yield app
    finally:
        app.stop()
        for thread in threads:
            thread.join(60)
        server.stop()


class RawTab:
    """A tab without a browser: a raw websocket client that speaks viser's protocol (msgpack
    messages, the ``viser-v<version>`` subprotocol), as a script or another site could."""

    def __init__(self, app, origin=None):
        import msgspec
        from websockets.sync.client import connect

        self.msgpack = msgspec.msgpack
        headers = {"Origin": origin} if origin else {}
        self.ws = connect(f"ws://127.0.0.1:{app.server.get_port()}", subprotocols=[f"viser-v{viser.__version__}"],
                          additional_headers=headers, max_size=None, open_timeout=10)
        self.closed = threading.Event()
        self.close_code = None
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self):
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                self.ws.recv()
        except ConnectionClosed as closed:
            self.close_code = closed.rcvd.code if closed.rcvd else None
        finally:
            self.closed.set()

    def send(self, message: dict) -> None:
        self.ws.send(self.msgpack.encode(message))

    def open(self):
        """Say hello as the viewer does: its first camera message makes it a client."""
        self.send({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [320.0, 240.0, -1200.0],
                   "fov": 0.8, "near": 1.0, "far": 12000.0, "image_height": 800, "image_width": 1280,
                   "look_at": [320.0, 240.0, 0.0], "up_direction": [0.0, -1.0, 0.0]})
        return self

    def set(self, handle, value) -> None:
        """A GuiUpdateMessage for ``handle``, with any value at all."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def close(self):
        self.ws.close()


@contextlib.contextmanager
def raw_tabs(app, count):
    """``count`` connected raw tabs, each rendered once, as ``Tab`` objects of the app."""
    before = set(app.tabs)
    clients = [RawTab(app).open() for _ in range(count)]
    wait_for(lambda: len(set(app.tabs) - before) == count and all(app.tabs[c].shown for c in set(app.tabs) - before),
             what="the raw tabs' first render")
    tabs = [app.tabs[c] for c in sorted(set(app.tabs) - before)]
    try:
        yield tabs
    finally:
        for client in clients:
            client.close()
