"""`grasp-viz serve`: the browser tool on viser. It draws and routes events, nothing more.

One module per panel, each with its controls, their callbacks and its overlays:

- ``browse``: previous / next, jump to an id, the filter, layers and thresholds, the overlays,
  what a click selects and its details;
- ``edit``: labels -- draw, drag handles, delete, accept, accept all, undo / redo, export;
- ``review``: the queue of confident predictions that no label covers;
- ``retrain``: fine-tuning in a child process, the model menu, before / after;
- ``dataset``: Tables I and II and the figures over every scored image;
- ``teach``: the paper's mechanism on the image on screen.

``core`` wires them to the session, the tabs and the render loop; ``scene`` holds the drawing
helpers; ``panel`` what every panel shares (``Tab``, ``Frame``, ``Panel``). The pure logic
they draw from is in ``grasp_viz.view`` and ``grasp_viz.teach``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import viser

from grasp_viz.app.core import App, allowed, refuse_foreign_origins, same_origin
from grasp_viz.app.panel import Tab
from grasp_viz.app.scene import ray_to_pixel, rectangle_segments
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector
from grasp_viz.predictions import coverage, matched
from grasp_viz.session import Session

__all__ = ["App", "Tab", "allowed", "ray_to_pixel", "rectangle_segments", "refuse_foreign_origins", "same_origin",
           "serve"]


def serve(dataset, checkpoint=None, host: str = "127.0.0.1", port: int = 8080, full_image: bool = False,
          labels=None, predictions=None, ready: threading.Event | None = None,
          stop: threading.Event | None = None, device: str = "auto", tta: bool = False, compare=None,
          cache: Path | None = None, rerank: bool = True) -> None:
    """Run the tool until Ctrl-C / SIGTERM (or ``stop`` is set). A labelled Cornell root gets
    a label store in ``labels`` (default: ``labels.default_labels_dir``). With ``predictions``
    (a file as ``predict`` writes it) another detector's grasps are shown and scored. ``tta``:
    the model's test-time augmentation (``detector.py``) and ``rerank``: apply a checkpoint's
    re-ranker (``rerank.py``), both kept for the models a retrain adopts and for model B.
    ``compare``: a second checkpoint or predictions file shown beside it (``app/compare.py``).
    ``cache``: the folder of the prediction cache (default ``cache.default_cache_dir()``), so
    that reopening a dataset runs no network."""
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
    detector = Detector.load(checkpoint, device, tta, rerank)
    if predictions is None and (notice := detector.order_notice(full_image)):
        print(notice)
    name = "shipped" if checkpoint is None or Path(checkpoint).resolve() == DEFAULT_CHECKPOINT.resolve() \
        else Path(checkpoint).name
    external = None
    if predictions is not None:
        from grasp_viz.predictions import load_predictions

        external = load_predictions(predictions)
        print(coverage(*matched(external, [e.image_path.name for e in entries], predictions), len(entries)))
        name = f"predictions {Path(predictions).name}"
    from grasp_viz.cache import default_cache_dir
    from grasp_viz.session import second_model

    session = Session(entries, detector, full_image=full_image, labels=store, model=name, predictions=external,
                      cache_dir=cache or default_cache_dir())
    other = None if compare is None else second_model(session, compare)
    if other is not None:
        print(f"comparing with {other.model} (B)")
    server = viser.ViserServer(host=host, port=port, verbose=False)
    real = server.get_port()
    if port and real != port:  # --port 0 asks for any free port
        print(f"port {port} is busy: viser moved to {real}")
    print(f"grasp-viz serving {len(session.entries)} images from {dataset} at http://{host}:{real}", flush=True)
    app = App(server, session, host, compare=other)
    threads = [threading.Thread(target=app.run, name="render", daemon=True),
               threading.Thread(target=app.score_all, name="score-all", daemon=True),
               threading.Thread(target=app.retrain.watch, name="retrain-watch", daemon=True)]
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
