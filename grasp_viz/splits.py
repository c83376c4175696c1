"""Cross-validation folds for Cornell: image-wise and object-wise, and their split files.

Image-wise folds put every image in a random fold; object-wise folds keep all images of one
physical object in the same fold, so a model is tested on objects it has never seen (the
two protocols of Lenz et al. 2015). Both are deterministic per seed and independent of the
order in which ids are given. The image -> object map comes from a ``z.txt``-style file or,
for a Jacquard root, from its ids (``<n>_<object>``), which need no file.

Split file: one line ``<image id> <fold>`` per image (fold 0-based), ``#`` comment lines
for what made it (kind, k, seed), e.g.::

    # grasp-viz split: 5 folds, 100 images
    # object folds, k=5, seed=0
    pcd0100 3
"""

from __future__ import annotations

import random
import re
from pathlib import Path

from grasp_viz import jacquard
from grasp_viz.cornell import CornellFormatError, atomic_write_text

_IMAGE_ID = re.compile(r"(?:pcd)?(\d+)")  # pcd0100, 0100 and 100 are the same image


def read_object_map(path) -> dict[str, str]:
    """Image id -> object id from a Cornell ``z.txt``-style file, or from a Jacquard root
    (a folder, as ``find_object_map`` gives it), whose ids ``<n>_<object>`` name the object.

    Each line is ``image_id object_id [category ...]``, whitespace separated; ``#`` starts a
    comment. Image ids ``pcd0100``, ``0100`` and ``100`` all become ``pcd0100``. Repeated
    identical lines are fine (the official z.txt has many).

    Raises:
        CornellFormatError: a line with fewer than 2 fields, an id that is not an image id,
            or an image mapped to two different objects; a folder with no Jacquard images,
            or one whose id is not ``<n>_<object>``.
    """
    path = Path(path)
    if path.is_dir():
        return jacquard.object_map(path)
    object_of, line_of = {}, {}
    for number, line in enumerate(path.read_text(encoding="utf-8").split("\n"), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) < 2:
            raise CornellFormatError(
                path, number, f"expected 'image_id object_id ...', got {line.strip()!r}")
        match = _IMAGE_ID.fullmatch(fields[0])
        if match is None:
            raise CornellFormatError(path, number, f"not an image id: {fields[0]!r}")
        image, obj = f"pcd{int(match[1]):04d}", fields[1]
        if object_of.get(image, obj) != obj:
            raise CornellFormatError(path, number, f"{image} is object {obj} here but "
                                     f"{object_of[image]} on line {line_of[image]}")
        object_of.setdefault(image, obj)
        line_of.setdefault(image, number)
    return object_of


def image_folds(ids, k: int = 5, seed: int = 0) -> list[list[str]]:
    """Split image ids into ``k`` random folds whose sizes differ by at most 1.

    Returns:
        ``k`` lists of ids, each sorted.
    """
    order = _sorted_unique(ids)
    _check_k(k, len(order), "images")
    random.Random(seed).shuffle(order)
    return [sorted(order[i::k]) for i in range(k)]


def object_folds(ids, object_of: dict[str, str], k: int = 5, seed: int = 0) -> list[list[str]]:
    """Split image ids into ``k`` folds so that no object has images in two folds.

    Objects are shuffled (seeded), then placed largest first, each into the fold with the
    fewest images so far (the lowest index on a tie); the shuffle decides among objects of
    equal size. Fold sizes then differ by at most the largest object's image count.

    Args:
        ids: image ids to split.
        object_of: image id -> object id; may hold more images than ``ids``.
    Returns:
        ``k`` lists of ids, each sorted.
    """
    ids = _sorted_unique(ids)
    missing = [i for i in ids if i not in object_of]
    if missing:
        raise ValueError(f"{len(missing)} image(s) without an object, first {missing[0]}")
    groups: dict[str, list[str]] = {}
    for i in ids:
        groups.setdefault(object_of[i], []).append(i)
    _check_k(k, len(groups), "objects")
    objects = sorted(groups)
    random.Random(seed).shuffle(objects)
    objects.sort(key=lambda o: len(groups[o]), reverse=True)  # stable: keeps shuffled ties
    folds: list[list[str]] = [[] for _ in range(k)]
    for obj in objects:
        min(folds, key=len).extend(groups[obj])
    return [sorted(fold) for fold in folds]


def _sorted_unique(ids) -> list[str]:
    # Sorting first makes the folds depend on the set of ids, not on their order.
    ids = sorted(ids)
    repeated = [a for a, b in zip(ids, ids[1:]) if a == b]
    if repeated:
        raise ValueError(f"id {repeated[0]} is given twice")
    return ids


def _check_k(k: int, count: int, what: str) -> None:
    if not 1 <= k <= count:
        raise ValueError(f"k={k} folds need 1 <= k <= the number of {what}, {count}")


def write_split(path, folds: list[list[str]], comment: str = "") -> None:
    """Write folds as a split file (atomically); ``comment`` lines go in the header.

    Raises:
        ValueError: an empty fold or an id in two folds, which the file could not hold.
    """
    fold_of = {}
    for index, fold in enumerate(folds):
        if not fold:
            raise ValueError(f"fold {index} is empty")
        for i in fold:
            if i in fold_of:
                raise ValueError(f"{i} is twice, in folds {fold_of[i]} and {index}")
            fold_of[i] = index
    header = [f"grasp-viz split: {len(folds)} folds, {len(fold_of)} images",
              *comment.splitlines()]
    lines = [f"# {h}".rstrip() for h in header]
    lines += [f"{i} {f}" for i, f in sorted(fold_of.items())]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_split(path) -> list[list[str]]:
    """Folds of a split file, each sorted.

    Raises:
        CornellFormatError: a line that is not ``<id> <fold>``, an id twice, or a fold
            number with no image (whole file, no line).
    """
    path = Path(path)
    fold_of, line_of = {}, {}
    for number, line in enumerate(path.read_text(encoding="utf-8").split("\n"), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 2 or not re.fullmatch(r"[0-9]+", fields[1]):
            raise CornellFormatError(
                path, number, f"expected '<image id> <fold>', got {line.strip()!r}")
        image, fold = fields[0], int(fields[1])
        if image in fold_of:
            raise CornellFormatError(
                path, number, f"{image} is listed twice, first on line {line_of[image]}")
        fold_of[image], line_of[image] = fold, number
    if not fold_of:
        raise CornellFormatError(path, None, "no images")
    folds: list[list[str]] = [[] for _ in range(max(fold_of.values()) + 1)]
    for image, fold in sorted(fold_of.items()):
        folds[fold].append(image)
    empty = [f for f, fold in enumerate(folds) if not fold]
    if empty:
        raise CornellFormatError(path, None, f"fold {empty[0]} has no image")
    return folds


def find_object_map(root) -> Path:
    """Where a dataset root's object map is, for ``read_object_map``: ``objects*.txt``, else
    ``z.txt``, else ``processedData/z.txt`` (where the original Cornell download keeps it),
    else, for a Jacquard root, the root itself (its ids carry their objects).

    Raises:
        FileNotFoundError: none of these.
    """
    root = Path(root)
    candidates = [*sorted(root.glob("objects*.txt")),
                  root / "z.txt", root / "processedData" / "z.txt"]
    found = [path for path in candidates if path.is_file()]
    if found:
        return found[0]
    if jacquard.first_file(root, (jacquard.RGB_SUFFIX,)) is not None:
        return root
    raise FileNotFoundError(
        f"no object map (objects*.txt or z.txt) in {root}; pass one with --objects")
