"""Where the files that the project ships live: the shipped model and the demo set.

In the repository they are the folders ``model/`` and ``datasets/`` beside the package, their
one source. A built sdist or wheel carries them inside the package, as ``grasp_viz/model`` and
``grasp_viz/datasets`` (``[tool.setuptools.package-dir]`` in pyproject.toml maps them there).
``importlib.resources`` finds the installed package from any working directory; a source
checkout or an editable install, which has no copies inside the package, uses the folders
beside it.
"""

from importlib.resources import files
from pathlib import Path

PACKAGE_DIR = Path(str(files("grasp_viz")))
REPO_ROOT = PACKAGE_DIR.parent


def _shipped(name: str) -> Path:
    inside = PACKAGE_DIR / name  # a wheel or a non-editable install
    return inside if inside.is_dir() else REPO_ROOT / name


DATASETS_DIR = _shipped("datasets")
DEMO_ROOT = DATASETS_DIR / "demo"  # the generated demo set, Cornell layout (flat)
MODEL_DIR = _shipped("model")
