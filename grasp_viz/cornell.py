"""Read the Cornell Grasp Dataset: images and grasp rectangles, checked at the edge.

Layout. A root holds folders ``01`` ... ``10`` with ``pcdXXXXr.png``, ``pcdXXXXcpos.txt`` and
``pcdXXXXcneg.txt`` (the original layout), or holds those files directly (a flat copy, such
as the demo set); both are found, and may be mixed. A sample's id is the image name without
``r.png`` (``pcd0100``). ``cpos`` is required, ``cneg`` optional (missing = no negatives).
A root in the Jacquard dataset's layout is read too (``grasp_viz.jacquard``), into the same
samples; a root holding files of both is an error.

Label files. Four lines ``x y`` per rectangle, one corner per line in the order
``p0 p1 p2 p3`` (p0->p1 the opening edge), projected with ``geometry.corners_to_grasps``;
coordinates are used as written (no -1 shift). CRLF, trailing spaces and blank lines are
accepted. A rectangle with a NaN corner (the real data has a few) is dropped and reported.
Anything else that is wrong raises ``CornellFormatError`` as ``"<path>:<line>: <message>"``;
``open_cornell(..., strict=False)`` instead skips the sample and records that text.
"""

from __future__ import annotations

import math
import os
import stat
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from grasp_viz.geometry import corners_to_grasps, grasps_to_corners

# Hand-clicked corners may spill a little past the border when a grasp sits at the edge of
# the image, but a corner further out than a quarter of the image is a typo or a label file
# paired with the wrong image. (On the real data every corner lies inside the image.)
OUTSIDE_MARGIN = 0.25
# A side shorter than this (pixels) is zero: it is below the files' resolution ('%.3f').
MIN_SIDE = 1e-3
IMAGE_SUFFIX, POS_SUFFIX, NEG_SUFFIX = "r.png", "cpos.txt", "cneg.txt"
BACKGROUNDS = "backgrounds"  # a folder of the original download: empty tables, no labels


class CornellFormatError(ValueError):
    """A problem in a data file, located: ``str(e)`` is ``"<path>:<line>: <message>"``.

    ``line`` is the file's real 1-based line number, or ``None`` for a whole-file problem
    (then ``str(e)`` is ``"<path>: <message>"``).
    """

    def __init__(self, path, line: int | None, message: str):
        self.path, self.line, self.message = Path(path), line, message
        where = str(path) if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True, eq=False)
class Sample:
    """One image and its labels. ``pos`` and ``neg`` are read-only (they are shared)."""

    id: str
    image_path: Path
    image_size: tuple[int, int]  # (W, H), from the PNG header
    pos_path: Path
    neg_path: Path  # may not exist: then ``neg`` is empty
    pos: np.ndarray  # (N, 5) float64 grasps (x, y, w, h, theta)
    neg: np.ndarray  # (M, 5)


@dataclass
class Summary:
    """What ``open_cornell`` found. Counts cover the samples that were kept."""

    root: Path
    kind: str = "Cornell"  # or "Jacquard": the dataset whose layout the root has
    images: int = 0
    pos_rectangles: int = 0  # as in the files, dropped ones included
    pos_valid: int = 0
    pos_dropped: int = 0  # rectangles with a NaN corner
    neg_rectangles: int = 0
    neg_valid: int = 0
    neg_dropped: int = 0
    empty_files: list[Path] = field(default_factory=list)  # label files with no rectangle
    skipped: list[str] = field(default_factory=list)  # ids of samples skipped (lenient mode)
    warnings: list[str] = field(default_factory=list)  # "path:line: message", drops and skips

    def report(self) -> str:
        """Human-readable multi-line text, as printed by ``grasp-viz data PATH``."""
        nan = "NaN corners" if self.kind == "Cornell" else "NaN values"  # Jacquard: x;y;theta;w;h
        lines = [
            f"{self.kind} data at {self.root}",
            f"  images: {self.images} ({len(self.skipped)} skipped)",
            f"  positive rectangles: {self.pos_rectangles} "
            f"({self.pos_valid} valid, {self.pos_dropped} dropped for {nan})",
            f"  negative rectangles: {self.neg_rectangles} "
            f"({self.neg_valid} valid, {self.neg_dropped} dropped for {nan})",
            f"  empty label files: {len(self.empty_files)}",
            *(f"    {p}" for p in self.empty_files),
            f"  warnings: {len(self.warnings)}",
            *(f"    {w}" for w in self.warnings),
        ]
        return "\n".join(lines)


@dataclass(frozen=True)
class _Labels:
    """One parsed label file: the valid grasps, the drop warnings, the rectangles read."""

    path: Path | None  # None: there is no file (a missing cneg)
    grasps: np.ndarray  # (N, 5)
    dropped: list[str]
    count: int


def read_rectangles(path, image_size=None) -> tuple[np.ndarray, list[str]]:
    """Grasps of one Cornell label file.

    Args:
        path: a ``cpos``/``cneg`` file.
        image_size: ``(W, H)`` of its image, to reject corners far outside it; ``None``
            skips that check.
    Returns:
        ``(N, 5)`` float64 grasps of the valid rectangles, and one ``"path:line: ..."``
        warning per rectangle dropped for a NaN corner.
    Raises:
        CornellFormatError: on anything malformed.
    """
    labels = _read_labels(Path(path), image_size)
    return labels.grasps, labels.dropped


def _read_labels(path: Path, image_size) -> _Labels:
    # latin-1 decodes any byte, so garbage surfaces as a located "not a number" error;
    # split on "\n" alone, because str.splitlines also breaks on \f, \x1c... and would
    # shift line numbers.
    lines = path.read_bytes().decode("latin-1").split("\n")
    points, numbers = [], []  # (x, y) and real line number of each non-blank line
    for number, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 2:
            raise CornellFormatError(
                path, number, f"expected 2 numbers 'x y', got {line.strip()!r}")
        points.append([_number(path, number, t) for t in tokens])
        numbers.append(number)
    if len(points) % 4:
        start = numbers[len(points) - len(points) % 4]
        raise CornellFormatError(
            path, start, f"incomplete rectangle: {len(points) % 4} corner line(s), need 4")

    corners = np.array(points, dtype=np.float64).reshape(-1, 4, 2)  # (R, 4, 2)
    grasps = corners_to_grasps(corners)  # (R, 5), NaN rows for NaN corners
    has_nan = np.isnan(corners).any(axis=(1, 2))  # (R,)
    dropped = []
    for i in range(len(corners)):
        first = numbers[4 * i]
        if has_nan[i]:
            dropped.append(f"{path}:{first}: rectangle with a NaN corner dropped")
            continue
        if image_size is not None:
            _check_inside(path, corners[i], numbers[4 * i:4 * i + 4], image_size)
        w, h = grasps[i, 2:4]
        if min(w, h) < MIN_SIDE:
            raise CornellFormatError(
                path, first, f"degenerate rectangle: w={w:.4g}, h={h:.4g} after projection")
    return _Labels(path, grasps[~has_nan], dropped, len(corners))


def _number(path: Path, number: int, token: str, what: str = "coordinate") -> float:
    """``token`` as a float, NaN included (the caller drops its rectangle); an infinite
    ``what`` or a token that is no number is an error at line ``number``."""
    try:
        value = float(token)
    except ValueError:
        raise CornellFormatError(path, number, f"not a number: {token!r}") from None
    if math.isinf(value):
        raise CornellFormatError(path, number, f"infinite {what}: {token!r}")
    return value


def within_margin(points: np.ndarray, image_size) -> np.ndarray:
    """``(..., 2)`` points -> ``(...,)`` bool: inside the ``OUTSIDE_MARGIN`` band around a
    ``(W, H)`` image (the label store checks its grasps with this too)."""
    size = np.asarray(image_size, float)
    return ((points >= -OUTSIDE_MARGIN * size) & (points <= (1 + OUTSIDE_MARGIN) * size)).all(axis=-1)


def _check_inside(path: Path, corners: np.ndarray, numbers: list[int], image_size) -> None:
    """Raise at the first of the ``(4, 2)`` corners beyond ``OUTSIDE_MARGIN`` of the image."""
    for (x, y), number, inside in zip(corners, numbers, within_margin(corners, image_size)):
        if not inside:
            raise CornellFormatError(
                path, number, f"corner ({x:g}, {y:g}) is far outside the {image_size[0]}x{image_size[1]} image")


def write_rectangles(path, grasps) -> None:
    """Write grasps ``(N, 5)`` as a Cornell label file: 4 lines ``"x y"`` per rectangle.

    Corners come from ``geometry.grasps_to_corners``, with 3 decimals and LF line endings,
    so ``read_rectangles`` gives the grasps back within 1e-3. The file is replaced
    atomically: a reader never sees half of it.
    """
    corners = grasps_to_corners(_writable(grasps)).reshape(-1, 2)  # (4N, 2)
    atomic_write_text(path, "".join(f"{x:.3f} {y:.3f}\n" for x, y in corners))


def _writable(grasps) -> np.ndarray:
    """``grasps`` as ``(N, 5)`` float64 if a label file can hold them and be read back
    (finite, w and h at least ``MIN_SIDE``), else ``ValueError``."""
    grasps = np.asarray(grasps, dtype=np.float64)
    if grasps.ndim != 2 or grasps.shape[1] != 5:
        raise ValueError(f"grasps must be (N, 5), got {grasps.shape}")
    if not np.isfinite(grasps).all() or (grasps[:, 2:4] < MIN_SIDE).any():
        raise ValueError("grasps must be finite with w, h > 0, or they cannot be read back")
    return grasps


def atomic_write_text(path, text: str) -> None:
    """Replace ``path`` with ``text``: temp file in the same folder, fsync, ``os.replace``."""
    path = Path(path)
    temp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(temp, "x", encoding="utf-8", newline="\n") as f:  # "x": honours the umask
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)


@dataclass(frozen=True)
class CornellDataset:
    """The samples of a Cornell root, by id. Iterating yields samples in id order."""

    root: Path
    samples: dict[str, Sample]  # sorted by id
    summary: Summary

    @property
    def ids(self) -> list[str]:
        return list(self.samples)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, id: str) -> Sample:
        try:
            return self.samples[id]
        except KeyError:
            raise KeyError(f"no sample {id!r} in {self.root}") from None

    def __iter__(self):
        return iter(self.samples.values())

    def load_image(self, id: str) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB pixels of sample ``id``, whatever the file's mode."""
        return load_image(self[id].image_path)


def open_cornell(root, strict: bool = True, decode_images: bool = False) -> CornellDataset:
    """Find and read every sample under ``root``: a Cornell root (flat, one folder level
    down, or both) or a Jacquard root (``grasp_viz.jacquard``), told apart by their files.

    Args:
        root: the dataset folder.
        strict: raise on the first malformed sample; with ``False`` skip it and record
            the error text in ``summary.skipped`` / ``summary.warnings``. Layout errors
            (no images, a duplicate id, Cornell and Jacquard files in one root) raise in
            both modes.
        decode_images: decode every image now, to find corrupt files up front (slow);
            otherwise only the PNG headers are read, for the image sizes.
    Raises:
        CornellFormatError: see above.
    """
    from grasp_viz import jacquard  # here, not at the top: jacquard imports this module

    root = Path(root)
    kind = _kind(root)
    summary = Summary(root=root, kind=kind)
    samples = {}
    images = jacquard.find_images(root) if kind == "Jacquard" else _find_images(root)
    for id, image_path in images.items():
        try:
            sample, pos, neg = _read_sample(id, image_path, decode_images, kind)
        except CornellFormatError as error:
            if strict:
                raise
            summary.skipped.append(id)
            summary.warnings.append(str(error))
            continue
        samples[id] = sample
        summary.images += 1
        summary.pos_rectangles += pos.count
        summary.pos_valid += len(pos.grasps)
        summary.pos_dropped += len(pos.dropped)
        summary.neg_rectangles += neg.count
        summary.neg_valid += len(neg.grasps)
        summary.neg_dropped += len(neg.dropped)
        summary.empty_files += [f.path for f in (pos, neg) if f.path and f.count == 0]
        summary.warnings += pos.dropped + neg.dropped
    return CornellDataset(root, samples, summary)


def _kind(root: Path) -> str:
    """``"Cornell"`` or ``"Jacquard"``: which dataset's files ``root`` holds (Cornell when it
    holds neither, so that the error then names Cornell's files)."""
    from grasp_viz import jacquard

    if not root.is_dir():
        raise CornellFormatError(root, None, "not a folder")
    cornell = next((p for folder in _folders(root) for suffix in (IMAGE_SUFFIX, POS_SUFFIX)
                    for p in folder.glob("*" + suffix)), None)
    other = jacquard.first_file(root)
    if cornell and other:
        raise CornellFormatError(root, None, f"holds both Cornell ({cornell}) and Jacquard ({other}) "
                                 "files; point at one dataset's folder")
    return "Jacquard" if other else "Cornell"


def _folders(root: Path) -> list[Path]:
    """Where a Cornell root keeps its files: ``root`` and its immediate subfolders."""
    # A full Cornell download also has backgrounds/ (pcdbXXXXr.png), which holds no samples.
    return [root, *sorted(p for p in root.iterdir() if p.is_dir() and p.name != BACKGROUNDS)]


def _find_images(root: Path) -> dict[str, Path]:
    """Image path by id, sorted by id, from ``root`` and its immediate subfolders."""
    found = {}
    for folder in _folders(root):
        for image in sorted(folder.glob("*" + IMAGE_SUFFIX)):
            id = image.name[:-len(IMAGE_SUFFIX)]
            if id in found:
                raise CornellFormatError(image, None, f"duplicate id {id}, also {found[id]}")
            found[id] = image
    if not found:
        raise CornellFormatError(root, None, f"no *{IMAGE_SUFFIX} images here or in its immediate subfolders "
                                 "(Cornell), nor *_RGB.png below it (Jacquard)")
    return dict(sorted(found.items()))


def _read_sample(id: str, image_path: Path, decode: bool, kind: str) -> tuple[Sample, _Labels, _Labels]:
    """One image's sample, with its positive and negative label files as read."""
    from grasp_viz import jacquard

    if kind == "Jacquard":
        (pos_path, neg_path), read = jacquard.label_paths(image_path, id), jacquard.read_labels
    else:
        pos_path, neg_path = image_path.with_name(id + POS_SUFFIX), image_path.with_name(id + NEG_SUFFIX)
        read = _read_labels
    if not pos_path.is_file():
        raise CornellFormatError(image_path, None, f"its label file {pos_path.name} is missing")
    # (H, W, 3)[1::-1] is (W, H), the order of PIL's size and of read_rectangles.
    size = load_image(image_path).shape[1::-1] if decode else _header_size(image_path)
    pos = read(pos_path, size)
    if kind == "Cornell" and neg_path.is_file():  # Jacquard has no negatives
        neg = _read_labels(neg_path, size)
    else:
        neg = _Labels(None, np.empty((0, 5)), [], 0)
    for grasps in (pos.grasps, neg.grasps):
        grasps.flags.writeable = False  # samples are shared, e.g. by augmentation workers
    sample = Sample(id, image_path, tuple(size), pos_path, neg_path, pos.grasps, neg.grasps)
    return sample, pos, neg


_NOT_REGULAR = {stat.S_IFIFO: "a named pipe", stat.S_IFDIR: "a folder", stat.S_IFSOCK: "a socket",
                stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device"}


def check_regular_file(path) -> Path:
    """``path`` if it is a regular file (links followed), else ``CornellFormatError``.

    Checked by type, before any ``open``: opening a named pipe blocks until something
    writes to it, and a device may never end.
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except OSError as error:
        raise CornellFormatError(path, None, f"cannot read it: {error.strerror}") from None
    if not stat.S_ISREG(mode):
        kind = _NOT_REGULAR.get(stat.S_IFMT(mode), "a special file")
        raise CornellFormatError(path, None, f"not a regular file ({kind})")
    return path


# PIL reports a corrupt file through many exception types (UnidentifiedImageError,
# OSError, SyntaxError, ValueError, zlib.error, ...); any of them means "cannot decode".
def _header_size(path: Path) -> tuple[int, int]:
    """``(W, H)`` from the image header, without decoding the pixels."""
    check_regular_file(path)
    try:
        with Image.open(path) as image:
            return image.size
    except Exception as error:
        raise CornellFormatError(path, None, f"cannot read image header: {error}") from None


def load_image(path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB pixels of an image file."""
    check_regular_file(path)
    try:
        with Image.open(path) as image:
            return np.array(image.convert("RGB"), dtype=np.uint8)  # a copy the caller owns
    except Exception as error:
        raise CornellFormatError(path, None, f"cannot decode image: {error}") from None


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def list_images(path) -> list[Path]:
    """The images a path names: a file itself; a Cornell root's ``*r.png`` (there and one
    folder down); a Jacquard root's ``*_RGB.png`` (not its masks); otherwise the image files
    in the folder. Each is a regular file (checked now, so that a named pipe is an error up
    front, not a blocked read later)."""
    from grasp_viz import jacquard

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file or folder: {path}")
    if not path.is_dir():
        return [check_regular_file(path)]
    cornell = sorted(path.glob("*" + IMAGE_SUFFIX)) + sorted(path.glob("*/*" + IMAGE_SUFFIX))
    images = cornell or jacquard.rgb_images(path) or sorted(
        p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    return [check_regular_file(p) for p in images]


def is_labelled_root(path) -> bool:
    """Whether ``path`` is a folder of labelled images, as ``open_cornell`` reads it: Cornell
    ``*cpos.txt`` there or one folder down, or Jacquard ``*_grasps.txt`` anywhere below it
    (hidden folders left out). Each search stops at its first match."""
    from grasp_viz import jacquard

    path = Path(path)
    return path.is_dir() and (any(path.glob("*" + POS_SUFFIX)) or any(path.glob("*/*" + POS_SUFFIX))
                              or jacquard.first_file(path, (jacquard.GRASPS_SUFFIX,)) is not None)
