"""`grasp-viz bench --browser`: what a user waits for, measured in a real headless Chromium.

Two gestures, each repeated: a Score-slider change and a switch to the next image (N). For
each, the time from the gesture in the page until the canvas pixels change, with the server's
own render time for the same gesture beside it (the rest is transport, the browser's work and
the polling). Pixels are read by screenshots, so the figures are rounded up to one screenshot
(tens of ms under software GL). Chromium is Debian's (``/usr/bin/chromium``), driven by
Playwright with ``executable_path``; never ``playwright install``.
"""

from __future__ import annotations

import io
import statistics
import threading
import time
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
CHANGED = 50  # pixels changed by more than 40 (of 255) in some channel: "the picture changed" (thin lines too)


def _canvas(page) -> np.ndarray:
    from PIL import Image

    box = page.locator("canvas").first.bounding_box()
    # Leave out the top-left corner, where viser shows its software-WebGL notice.
    clip = {"x": box["x"] + 320, "y": box["y"] + 160, "width": box["width"] - 340, "height": box["height"] - 200}
    return np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip))).convert("RGB")).astype(np.float32)


def _changed(a: np.ndarray, b: np.ndarray) -> int:
    return int((np.abs(a - b).max(axis=-1) > 40).sum())


def _until_changed(page, before: np.ndarray, timeout: float) -> float | None:
    """Seconds until the canvas differs from ``before`` (``None``: not within ``timeout``)."""
    tic = time.perf_counter()
    while time.perf_counter() - tic < timeout:
        if _changed(_canvas(page), before) > CHANGED:
            return time.perf_counter() - tic
    return None


def _settle(page, quiet: float = 0.6, timeout: float = 20.0) -> None:
    """Wait until the canvas stops changing (software GL fades frames in)."""
    last, still, end = _canvas(page), time.perf_counter(), time.perf_counter() + timeout
    while time.perf_counter() < end:
        time.sleep(0.1)
        now = _canvas(page)
        if _changed(now, last) > 0:
            last, still = now, time.perf_counter()
        elif time.perf_counter() - still > quiet:
            return


def run(dataset_root: Path, detector, repeats: int) -> list[str]:
    import viser
    from playwright.sync_api import sync_playwright

    from grasp_viz.app import App
    from grasp_viz.session import Session, open_entries

    session = Session(open_entries(dataset_root), detector)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = App(server, session)
    renders: list[float] = []
    render = app.render

    def timed(tab) -> None:
        tic = time.perf_counter()
        render(tab)
        renders.append(time.perf_counter() - tic)
    app.render = timed
    thread = threading.Thread(target=app.run, daemon=True)
    thread.start()
    rows = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{server.get_port()}")
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60000)
            end = time.monotonic() + 120
            while not any(t.shown for t in app.tabs.values()) and time.monotonic() < end:
                time.sleep(0.1)
            (tab,) = app.tabs.values()
            box = page.locator("xpath=//*[text()='Score ≥']/following::input[@type='text'][1]")
            results = {"slider": ([], []), "image": ([], [])}
            for i in range(repeats):
                for gesture in ("slider", "image"):
                    _settle(page)
                    before, done = _canvas(page), len(renders)
                    if gesture == "slider":  # Score ≥ between 0 (the top-10 drawn) and 0.99 (few or none)
                        box.fill("0.99" if box.input_value() != "0.99" else "0")
                        box.press("Enter")
                    else:
                        page.mouse.click(5, 5)
                        page.keyboard.press("n")
                    waited = _until_changed(page, before, 30.0)
                    end = time.monotonic() + 30
                    while len(renders) == done and time.monotonic() < end:
                        time.sleep(0.01)
                    if waited is not None and len(renders) > done:
                        results[gesture][0].append(waited)
                        results[gesture][1].append(renders[done])
            browser.close()
        for gesture, name in (("slider", "slider change"), ("image", "next image (N)")):
            pixels, server_side = results[gesture]
            if pixels:
                rows.append(f"browser: {name:<15} -> changed pixels {1e3 * statistics.median(pixels):7.0f} ms"
                            f"   server render {1e3 * statistics.median(server_side):7.1f} ms"
                            f"   (medians of {len(pixels)} of {repeats})")
            else:
                rows.append(f"browser: {name:<15} -> the canvas never changed in {repeats} tries")
    finally:
        app.stop()
        thread.join(30)
        server.stop()
    return rows


def main(dataset_root: Path, checkpoint: Path | None, repeats: int) -> None:
    from grasp_viz.detector import Detector

    if not Path(CHROMIUM).exists():
        raise SystemExit(f"{CHROMIUM} not found: apt-get install chromium (never `playwright install`)")
    detector = Detector.load(checkpoint)
    print(f"grasp-viz bench --browser on {dataset_root} (headless Chromium, software GL; {repeats} repeats)", flush=True)
    for row in run(dataset_root, detector, repeats):
        print(row, flush=True)
