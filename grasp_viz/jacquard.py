"""Read the Jacquard dataset's ground truth, converted to grasp-viz's convention here, at the edge.

``cornell.open_cornell`` reads a Jacquard root through this module, into the same samples as
a Cornell root; nothing downstream knows which format a dataset came in.

Layout. A root holds ``<category>/<object>/`` folders (or the files directly, or one level
down: the whole tree is searched, hidden files and folders left out), each with
``<n>_<object>_RGB.png`` and ``<n>_<object>_grasps.txt`` per scene (the ``_mask.png`` and
``_*_depth.tiff`` files are not read). A sample's id is the image name without ``_RGB.png``
(``0_1a2b3c``); it names its object (``1a2b3c``), which object-wise splits use. Jacquard's
images are 1024 x 1024; the size is read from each PNG header, as for Cornell. Jacquard has
no negative grasps.

Grasp files. One grasp per line, ``x;y;theta;w;h``: centre in pixels, theta in degrees,
``w`` the opening (jaw to jaw), ``h`` the jaw size. Jacquard repeats a grasp on consecutive
lines, once per jaw size; every line is kept (they are all valid grasps). CRLF, spaces around
the numbers and blank lines are accepted; an empty file is an image with no grasps. As in a
Cornell file, a line holding a NaN is dropped and reported, and anything else wrong -- not 5
numbers, not a number, infinite, ``w`` or ``h`` not positive, a grasp far outside the image
-- raises ``cornell.CornellFormatError`` as ``"<path>:<line>: <message>"``.

Angle. Jacquard's theta is measured in image coordinates, where y points down: a positive
theta turns the x axis towards +y, i.e. *clockwise* on screen (the dataset's description
says the angle is "horizontally mirrored"). Ours is counter-clockwise on screen
(``geometry.py``), so the sign flips, in ``from_jacquard`` / ``to_jacquard`` only. Evidence:
dougsm/ggcnn, ``utils/dataset_processing/grasp.py``: ``load_from_jacquard_file`` negates
theta before building its ``Grasp``, whose angle is counter-clockwise on screen (its
``GraspRectangle.angle`` is ``arctan2(-dy, dx)`` on row/column points, and ``as_gr`` opens
along ``(cos a, -sin a)`` in (x, y), as ours), and ``Grasp.to_jacquard`` negates it back when
writing; it passes ``w, h`` as its length (opening) and width (jaw). skumra/robotic-grasping
(GR-ConvNet) has the same file with the same reading. The dataset's own description of
``_grasps.txt`` (quoted in JustusDroege/grasp_dataset_convenience_pack, ``jac2cor.py``) gives
the field order, the mirrored angle and the repeated lines per jaw size.

Worked example: the line ``100;50;30;40;10`` is our grasp ``(100, 50, 40, 10, -30)``:
``u = (cos -30, -sin -30) = (0.866, 0.5)``, ``v = (sin -30, cos -30) = (-0.5, 0.866)``;
``p0 = (85.18, 35.67)``, ``p1 = (119.82, 55.67)``, ``p2 = (114.82, 64.33)``,
``p3 = (80.18, 44.33)``: the opening p0->p1 falls to the right on screen, the mirror image
(y -> 100 - y) of geometry.py's example ``(100, 50, 40, 10, 30)``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from grasp_viz.cornell import (MIN_SIDE, CornellFormatError, _check_inside, _Labels, _number, _writable,
                               atomic_write_text)
from grasp_viz.geometry import grasps_to_corners, normalize_angle

RGB_SUFFIX, GRASPS_SUFFIX = "_RGB.png", "_grasps.txt"
# Sample.neg_path of a Jacquard sample: Jacquard has no negatives, and no file of this name.
NO_NEGATIVES_SUFFIX = "_no_negatives.txt"
_ID = re.compile(r"\d+_(.+)")  # <n>_<object>


def from_jacquard(rows) -> np.ndarray:
    """Jacquard rows ``(N, 5)`` as ``(x, y, theta, w, h)`` -> our grasps ``(N, 5)`` as
    ``(x, y, w, h, theta)``: the columns reordered, theta negated and normalised."""
    x, y, theta, w, h = np.asarray(rows, dtype=np.float64).reshape(-1, 5).T
    return np.stack([x, y, w, h, normalize_angle(-theta)], axis=1)


def to_jacquard(grasps) -> np.ndarray:
    """Our grasps ``(N, 5)`` -> Jacquard rows ``(N, 5)``; the inverse of ``from_jacquard``."""
    x, y, w, h, theta = np.asarray(grasps, dtype=np.float64).reshape(-1, 5).T
    return np.stack([x, y, normalize_angle(-theta), w, h], axis=1)


def read_grasps(path, image_size=None) -> tuple[np.ndarray, list[str]]:
    """Grasps of one ``_grasps.txt`` file.

    Args:
        path: the file.
        image_size: ``(W, H)`` of its image, to reject grasps far outside it; ``None``
            skips that check.
    Returns:
        ``(N, 5)`` float64 grasps in our convention, and one ``"path:line: ..."`` warning
        per line dropped for a NaN.
    Raises:
        CornellFormatError: on anything malformed.
    """
    labels = read_labels(Path(path), image_size)
    return labels.grasps, labels.dropped


def read_labels(path: Path, image_size) -> _Labels:
    """``read_grasps`` with the counts that ``open_cornell`` sums into its summary."""
    # latin-1 and "\n" as in cornell._read_labels: any byte decodes, line numbers stay true.
    rows, numbers = [], []
    for number, line in enumerate(path.read_bytes().decode("latin-1").split("\n"), 1):
        text = line.strip()  # also the \r of CRLF
        if not text:
            continue
        fields = text.split(";")
        if len(fields) != 5:
            raise CornellFormatError(path, number, f"expected 5 numbers 'x;y;theta;w;h', got {text!r}")
        rows.append([_number(path, number, field.strip(), "value") for field in fields])
        numbers.append(number)
    grasps = from_jacquard(np.array(rows, dtype=np.float64).reshape(-1, 5))  # (R, 5)
    has_nan = np.isnan(grasps).any(axis=1)
    dropped = []
    for grasp, number, nan in zip(grasps, numbers, has_nan):
        if nan:
            dropped.append(f"{path}:{number}: grasp with a NaN value dropped")
            continue
        w, h = grasp[2:4]
        if min(w, h) < MIN_SIDE:
            raise CornellFormatError(path, number, f"w and h must be positive, got w={w:g}, h={h:g}")
        if image_size is not None:
            _check_inside(path, grasps_to_corners(grasp), [number] * 4, image_size)
    return _Labels(path, grasps[~has_nan], dropped, len(rows))


def write_grasps(path, grasps) -> None:
    """Write grasps ``(N, 5)`` as a Jacquard ``_grasps.txt`` file (atomically, LF, 3
    decimals), so that ``read_grasps`` gives them back within 1e-3."""
    rows = to_jacquard(_writable(grasps))
    atomic_write_text(path, "".join(";".join(f"{v:.3f}" for v in row) + "\n" for row in rows))


def label_paths(image: Path, id: str) -> tuple[Path, Path]:
    """``(grasps file, neg_path)`` of the sample whose image is ``image``."""
    return image.with_name(id + GRASPS_SUFFIX), image.with_name(id + NO_NEGATIVES_SUFFIX)


def _files(root: Path):
    """Every file below ``root``, folder by folder in name order, hidden ones left out
    (``.git``, macOS ``._*`` copies, the label store's temporary files)."""
    for folder, folders, names in os.walk(root):
        folders[:] = sorted(f for f in folders if not f.startswith("."))
        for name in sorted(names):
            if not name.startswith("."):
                yield Path(folder, name)


def first_file(root, suffixes: tuple[str, ...] = (RGB_SUFFIX, GRASPS_SUFFIX)) -> Path | None:
    """The first Jacquard file below ``root`` (by default an image or a grasps file), or
    ``None``; the search stops there."""
    return next((p for p in _files(Path(root)) if p.name.endswith(suffixes)), None)


def rgb_images(root) -> list[Path]:
    """Every ``*_RGB.png`` below ``root``, in path order."""
    return [p for p in _files(Path(root)) if p.name.endswith(RGB_SUFFIX)]


def find_images(root) -> dict[str, Path]:
    """Image path by id, sorted by id. Raises ``CornellFormatError`` on a duplicate id or
    when there is no image."""
    root, found = Path(root), {}
    for image in rgb_images(root):
        id = image.name[:-len(RGB_SUFFIX)]
        if id in found:
            raise CornellFormatError(image, None, f"duplicate id {id}, also {found[id]}")
        found[id] = image
    if not found:
        raise CornellFormatError(root, None, f"no *{RGB_SUFFIX} images below it")
    return dict(sorted(found.items()))


def object_map(root) -> dict[str, str]:
    """Image id -> object id of a Jacquard root, from the ids (``<n>_<object>``)."""
    object_of = {}
    for id, image in find_images(root).items():
        match = _ID.fullmatch(id)
        if match is None:
            raise CornellFormatError(image, None, f"not a Jacquard id '<n>_<object>': {id!r}")
        object_of[id] = match[1]
    return object_of
