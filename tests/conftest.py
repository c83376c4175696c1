import os
from pathlib import Path

import pytest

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
