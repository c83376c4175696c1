import os
from pathlib import Path

import pytest

from apptools import CHROMIUM, running, untrained_detector
from grasp_viz.app import App
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.session import Session, open_entries

SHARED = Path(__file__).resolve().parents[2] / "shared"  # beside the checkout


@pytest.fixture(scope="session", autouse=True)
def prediction_cache_home(tmp_path_factory):
    """Every ``serve`` of the tests (in this process or a child) caches its predictions in a
    folder of the test run, not in the user's ``~/.cache``."""
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))


@pytest.fixture(scope="session")
def cornell_root() -> Path:
    """The real Cornell root named by GRASP_VIZ_CORNELL (CI sets it; there a missing one fails)."""
    value = os.environ.get("GRASP_VIZ_CORNELL")
    if not value:
        message = "GRASP_VIZ_CORNELL is not set: tests on real Cornell data cannot run"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    root = Path(value)
    if not root.is_dir():
        pytest.fail(f"GRASP_VIZ_CORNELL={value} is not a directory")
    return root


def _data_path(variable: str, default: Path) -> Path:
    """A path from the environment (or its default); missing fails in CI and skips elsewhere."""
    path = Path(os.environ.get(variable, default))
    if not path.exists():
        message = f"{variable}: {path} not found"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def mobilenet_weights() -> Path:
    """torchvision's MobileNetV2 ImageNet file: $GRASP_VIZ_WEIGHTS or ../shared/weights."""
    return _data_path("GRASP_VIZ_WEIGHTS", SHARED / "weights/mobilenet_v2-b0353104.pth")


@pytest.fixture(scope="session")
def crops_root() -> Path:
    """The augmented Cornell crops: $GRASP_VIZ_CROPS or ../shared/data/cornell-crops."""
    return _data_path("GRASP_VIZ_CROPS", SHARED / "data/cornell-crops")


# --- the app's tests (tests/apptools.py) ---------------------------------------------------

@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for the module (Playwright's sync API allows one at a time)."""
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (apt-get install -y chromium)")
        pytest.skip("chromium is not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        yield browser
        browser.close()


@pytest.fixture
def told(monkeypatch):
    """Every notification the app sends: (client id, title, body, is an error)."""
    said = []
    original = App.tell

    def tell(self, client_id, title, body, error=True):
        said.append((client_id, title, body, error))
        original(self, client_id, title, body, error)
    monkeypatch.setattr(App, "tell", tell)
    return said


@pytest.fixture
def labelled(tmp_path, request):
    """The app on the demo set with a label store, its threads running (the background
    scorer too, for a test marked ``scoring``)."""
    from grasp_viz.cornell import open_cornell
    from grasp_viz.labels import LabelStore

    store = LabelStore(tmp_path / "labels", open_cornell(DEMO_ROOT))
    score = request.node.get_closest_marker("scoring") is not None
    with running(Session(open_entries(DEMO_ROOT), untrained_detector(), labels=store), score=score) as app:
        yield app, store
