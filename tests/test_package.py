"""The package as a user installs it: sdist and wheel built as a release would, the wheel
installed into a fresh virtual environment, the tool run from a folder outside the checkout."""

import json
import os
import re
import signal
import site
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile
from pathlib import Path

import pytest

from grasp_viz import __version__

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(venv bin folder, wheel)``: the wheel built from the sdist, installed with no index
    (the dependencies come from this Python's site-packages, as torch is reused in CI)."""
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(REPO)],
                   check=True, capture_output=True, timeout=600)
    (wheel,) = out.glob("*.whl")
    assert len(list(out.glob("*.tar.gz"))) == 1
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True,
                   timeout=300)  # without its own pip and setuptools: those of this Python, as torch needs
    # Run from a venv, "system" site-packages are the base interpreter's, not this venv's (where
    # torch is): list this Python's own site-packages too. Plain paths: their .pth files (the
    # checkout's editable install) are not run, so the checkout stays out of sight.
    (inner,) = (venv / "lib").glob("python*/site-packages")
    (inner / "outer.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--no-index", str(wheel)],
                   check=True, capture_output=True, timeout=600)
    return venv / "bin", wheel


def test_the_wheel_carries_the_model_its_card_and_the_demo_set(installed):
    _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"grasp_viz/model/fcgn_mobilenet_v2.pt", "grasp_viz/model/README.md",
            "grasp_viz/datasets/demo/objects.txt", "grasp_viz/datasets/demo/pcd0000r.png"} <= names
    assert sum(n.startswith("grasp_viz/datasets/demo/pcd") for n in names) == 3 * 30
    assert zipfile.ZipFile(wheel).read("grasp_viz/model/fcgn_mobilenet_v2.pt") == (REPO / "model/fcgn_mobilenet_v2.pt").read_bytes()


def test_the_installed_tool_predicts_and_finds_its_files_from_any_folder(installed, tmp_path):
    bin, _ = installed
    run = dict(cwd="/", capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": ""})
    version = subprocess.run([str(bin / "grasp-viz"), "--version"], **run)
    assert version.stdout.strip() == f"grasp-viz {__version__}"
    where = subprocess.run([str(bin / "python"), "-c", "import grasp_viz.paths as p; print(p.MODEL_DIR); print(p.DEMO_ROOT)"],
                           **run).stdout.split()
    assert all(Path(w).is_dir() and str(bin.parent) in w for w in where), where  # the venv's copies, not the checkout
    image = tmp_path / "scene.png"
    image.write_bytes((REPO / "datasets/demo/pcd0003r.png").read_bytes())
    predicted = subprocess.run([str(bin / "grasp-viz"), "predict", str(image)], **run)
    assert predicted.returncode == 0, predicted.stderr
    (result,) = json.loads(predicted.stdout)["images"]
    assert result["image"] == "scene.png" and len(result["grasps"]) == 10


def test_the_installed_tool_serves_its_demo_set_from_any_folder(installed, tmp_path):
    bin, _ = installed
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": "", "XDG_DATA_HOME": str(tmp_path)}
    proc = subprocess.Popen([str(bin / "grasp-viz"), "serve", "--port", str(port)], cwd="/", env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        end = time.monotonic() + 120
        while "serving" not in line and time.monotonic() < end:
            line = proc.stdout.readline()
        url = re.search(r"at (http://\S+)", line).group(1)
        assert "serving 30 images from" in line and "grasp_viz/datasets/demo" in line
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read().lower()
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0 and "grasp-viz stopped" in out
