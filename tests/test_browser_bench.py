import re
import shutil

import pytest

from grasp_viz.cli import main


def test_bench_browser_times_both_gestures_to_changed_pixels(capsys):
    if shutil.which("chromium") is None:
        pytest.fail("chromium is not installed (apt-get install -y chromium)")
    assert main(["bench", "--browser", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    for gesture in ("slider change", "next image \\(N\\)"):
        assert re.search(rf"browser: {gesture} +-> changed pixels +\d+ ms   server render +[\d.]+ ms   "
                         r"\(medians of [12] of 2\)", out), out
