"""What every panel shares: a connected tab (``Tab``), the frame one render draws from
(``Frame``), and the ``Panel`` interface core.py wires them through."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import viser

from grasp_viz.app.scene import Overlays
from grasp_viz.session import Entry, Result, Scored
from grasp_viz.view import View

if TYPE_CHECKING:
    from grasp_viz.app.core import App


@dataclass
class Tab:
    """One connected tab: its view state, its panel handles and what it shows now."""

    client: viser.ClientHandle
    view: View = field(default_factory=View)
    handles: dict = field(default_factory=dict)  # name -> GUI handle; each panel owns its names
    shown: tuple[str, str] | None = None  # (id, model name) on screen
    size: tuple[int, int] | None = None  # (H, W) of the image on screen, for the camera
    drawn: dict = field(default_factory=dict)  # kind -> (grasps, ids) drawn, for hit-testing
    labels: dict = field(default_factory=dict)  # uid -> Label as this tab last drew it: edits start from it
    revision: int = 0  # label revision of the image on screen
    drag_start: np.ndarray | None = None  # p0 of the grasp being drawn
    reviewing: tuple[str, str, int] | None = None  # (image id, model, anchor) at the head of the review queue
    error: str | None = None  # the last render error told to this tab (told once, not every frame)
    under: list = field(default_factory=list)  # what the last click hit, in the order repeats cycle through
    gallery: list = field(default_factory=list)  # ids of the gallery page on screen, tile by tile
    gallery_state: tuple | None = None  # what that page shows (None: no page on screen)
    overlays: Overlays = field(init=False)
    # One control change at a time: its value is read and applied under it, so that a slow
    # one cannot land after a later one (the last value always wins).
    controls: threading.RLock = field(default_factory=threading.RLock)
    put: dict = field(default_factory=dict)  # control name -> the view's value a render last showed on it

    def __post_init__(self):
        self.overlays = Overlays(self.client.scene)

    def show(self, name: str, value) -> None:
        """Show the view's ``value`` on control ``name`` when it differs from the value last shown
        there -- not whenever the control differs. viser stores a client's value before its
        callback runs (in a thread pool); a render in between that wrote the older view's value
        back would swallow the change, or a refusal of it. A control that already holds the
        value is not written (a server-side write runs the control's callbacks again)."""
        handle = self.handles[name]
        if self.put.get(name, handle.value) != value and handle.value != value:
            handle.value = value
        self.put[name] = value

    @property
    def id(self) -> int:
        return self.client.client_id


@dataclass(frozen=True)
class Frame:
    """What one render of a tab draws from, read once so that every panel shows the same."""

    id: str  # the image on screen
    position: str  # "**3 / 30** — pcd0002"
    scored: Scored  # its results with the current model
    entry: Entry  # its labels, in the order (and with the uids) of ``Tab.labels``
    size: tuple[int, int]  # (H, W)
    matrix: np.ndarray  # (2, 3) image -> network input
    figures: dict[str, Result]  # the top-1 of every image scored so far, this one included: the figures' data
    new_image: bool  # the image changed since the last render of this tab
    # the selection as checked against this frame's labels; one made since waits for the next frame
    selected: tuple | None


class Panel:
    """One folder (or a few) of one tab in the side panel: its controls, their callbacks and
    the overlays it draws. ``App`` builds every panel on each new tab (inside the panel's
    ``tab``) and calls ``draw`` on every render of that tab, inside one
    ``client.atomic()``. Callbacks change the tab's ``View`` (or the shared data, through
    the session) and ``app.mark`` the tab; they never draw."""

    tab: str | None = "Browse"  # the side panel's tab its folders go in; None: above the tabs, always shown

    def __init__(self, app: App):
        self.app = app

    def build(self, tab: Tab) -> None:
        raise NotImplementedError

    def draw(self, tab: Tab, frame: Frame) -> None:
        """Nothing per render by default: such a panel updates its controls from its callbacks."""


def os_reason(error: OSError) -> str:
    """An OS error as a user reads it: the reason and the file."""
    where = f" ({error.filename})" if error.filename else ""
    return f"{error.strerror or error}{where}"
