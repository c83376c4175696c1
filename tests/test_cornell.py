import os
import threading

import numpy as np
import pytest
from PIL import Image

from grasp_viz.cornell import (
    CornellFormatError,
    atomic_write_text,
    is_labelled_root,
    list_images,
    load_image,
    open_cornell,
    read_rectangles,
    write_rectangles,
)
from grasp_viz.geometry import angle_difference

# An axis-aligned rectangle: centre (20, 25), opening 20 along x, jaw 10 along y, theta 0.
RECT = "10 20\n30 20\n30 30\n10 30\n"
RECT_GRASP = [20, 25, 20, 10, 0]
# Opening edge p0->p1 straight up on screen (theta 90 = -90), jaw 4 px to the left.
UP_RECT = "10 10\n10 0\n6 0\n6 10\n"
UP_GRASP = [8, 5, 10, 4, -90]


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text.encode())
    return path


def make_sample(folder, id, pos=RECT, neg=UP_RECT, size=(64, 48), mode="RGB"):
    """Write ``<id>r.png`` (+ labels; ``None`` leaves a file out) and return the image path."""
    folder.mkdir(parents=True, exist_ok=True)
    image = folder / f"{id}r.png"
    Image.new(mode, size).save(image)
    if pos is not None:
        write(folder / f"{id}cpos.txt", pos)
    if neg is not None:
        write(folder / f"{id}cneg.txt", neg)
    return image


# --- label files -------------------------------------------------------------------------


def test_crlf_and_trailing_spaces_parse(tmp_path):
    text = "10 20 \r\n30 20\t\r\n  30 30\r\n10 30   \r\n" + UP_RECT.replace("\n", "\r\n")
    grasps, warnings = read_rectangles(write(tmp_path / "a.txt", text))
    assert grasps.shape == (2, 5) and grasps.dtype == np.float64
    np.testing.assert_allclose(grasps, [RECT_GRASP, UP_GRASP], atol=1e-12)
    assert warnings == []


def test_coordinates_are_used_as_written_with_no_shift(tmp_path):
    grasps, _ = read_rectangles(write(tmp_path / "a.txt", "0 0\n4 0\n4 2\n0 2\n"))
    np.testing.assert_allclose(grasps, [[2, 1, 4, 2, 0]])


def test_nan_rectangle_is_dropped_with_its_line(tmp_path):
    # Blank lines 1 and 6 do not shift the numbering: the NaN rectangle starts on line 7.
    text = "\n" + RECT + "\n" + "1 1\nNaN NaN\n3 3\n4 4\n" + UP_RECT
    path = write(tmp_path / "a.txt", text)
    grasps, warnings = read_rectangles(path)
    np.testing.assert_allclose(grasps, [RECT_GRASP, UP_GRASP], atol=1e-12)
    assert warnings == [f"{path}:7: rectangle with a NaN corner dropped"]


@pytest.mark.parametrize("text", ["", "\n\n", "\r\n  \r\n"])
def test_empty_file_has_no_rectangles(tmp_path, text):
    grasps, warnings = read_rectangles(write(tmp_path / "a.txt", text))
    assert grasps.shape == (0, 5) and warnings == []


MALFORMED = {
    "non-numeric token": (RECT + "1 2\n3 x\n5 6\n7 8\n", 6, "not a number: 'x'"),
    "three numbers": ("1 2\n3 4 5\n", 2, "expected 2 numbers"),
    "one number": (RECT + "\n7\n", 6, "expected 2 numbers"),
    "infinite": ("inf 2\n", 1, "infinite"),
    # 4 + 2 corner lines; the incomplete rectangle starts on line 6, after a blank line 5.
    "incomplete rectangle": (RECT + "\n1 1\n2 2\n", 6, "incomplete rectangle: 2 corner line"),
    # Image 100 x 50: x may go to 125; 126 on line 7 is out.
    "far outside": (RECT + "90 10\n120 10\n126 20\n90 20\n", 7, "far outside the 100x50 image"),
    "above the image": (RECT + "10 -13\n20 -13\n20 -10\n10 -10\n", 5, "far outside"),
    # Collinear corners project to h = 0.
    "degenerate": (RECT + "0 0\n10 0\n20 0\n10 0\n", 5, "degenerate rectangle"),
}


@pytest.mark.parametrize("name", MALFORMED)
def test_malformed_label_file_raises_with_file_and_line(tmp_path, name):
    text, line, fragment = MALFORMED[name]
    path = write(tmp_path / "pcd0001cpos.txt", text)
    with pytest.raises(CornellFormatError) as info:
        read_rectangles(path, image_size=(100, 50))
    assert str(info.value).startswith(f"{path}:{line}: ")
    assert fragment in str(info.value)
    assert (info.value.path, info.value.line) == (path, line)
    assert isinstance(info.value, ValueError)


def test_corners_just_outside_the_image_are_accepted(tmp_path):
    # -25 and 125 are the margin's limits for W = 100; -12.5 for H = 50.
    text = "-25 -12.5\n125 -12.5\n125 62.5\n-25 62.5\n"
    grasps, _ = read_rectangles(write(tmp_path / "a.txt", text), image_size=(100, 50))
    np.testing.assert_allclose(grasps, [[50, 25, 150, 75, 0]])


def test_without_image_size_far_corners_are_not_checked(tmp_path):
    grasps, _ = read_rectangles(write(tmp_path / "a.txt", "1000 0\n1010 0\n1010 5\n1000 5\n"))
    np.testing.assert_allclose(grasps, [[1005, 2.5, 10, 5, 0]])


def test_write_then_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    grasps = np.stack([rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(5, 100, 50),
                       rng.uniform(5, 40, 50), rng.uniform(-90, 90, 50)], -1)
    grasps[0, 4] = -90.0  # the edge of the angle range may come back as 89.99...
    path = tmp_path / "out" / "pcd0001cpos.txt"
    path.parent.mkdir()
    write_rectangles(path, grasps)
    back, warnings = read_rectangles(path)
    assert warnings == []
    np.testing.assert_allclose(back[:, :4], grasps[:, :4], atol=1e-3)
    assert angle_difference(back[:, 4], grasps[:, 4]).max() < 0.05  # 5e-4 px over w >= 5 px
    lines = path.read_bytes().split(b"\n")
    assert len(lines) == 4 * 50 + 1 and lines[-1] == b"" and b"\r" not in path.read_bytes()
    assert lines[0].count(b".") == 2 and len(lines[0].split()[0].split(b".")[1]) == 3
    assert os.listdir(path.parent) == [path.name]  # no temp file left behind


def test_write_rectangles_rejects_what_cannot_be_read_back(tmp_path):
    for bad in ([[1, 2, 3, 4]], [[1, 2, np.nan, 4, 0]], [[1, 2, 0, 4, 0]]):
        with pytest.raises(ValueError):
            write_rectangles(tmp_path / "a.txt", bad)
    assert not (tmp_path / "a.txt").exists()


def test_failed_atomic_write_leaves_no_temp_file(tmp_path):
    (tmp_path / "taken").mkdir()  # os.replace cannot put a file over a folder
    with pytest.raises(OSError):
        atomic_write_text(tmp_path / "taken", "1 2\n")
    assert os.listdir(tmp_path) == ["taken"]


# --- datasets ----------------------------------------------------------------------------


def test_flat_layout(tmp_path):
    for id in ("pcd0002", "pcd0001"):
        make_sample(tmp_path, id)
    data = open_cornell(tmp_path)
    assert data.ids == ["pcd0001", "pcd0002"] and len(data) == 2
    sample = data["pcd0001"]
    assert sample.image_path == tmp_path / "pcd0001r.png" and sample.image_size == (64, 48)
    np.testing.assert_allclose(sample.pos, [RECT_GRASP])
    np.testing.assert_allclose(sample.neg, [UP_GRASP], atol=1e-12)
    assert [s.id for s in data] == data.ids


def test_nested_and_mixed_layouts(tmp_path):
    make_sample(tmp_path / "02", "pcd0200")
    make_sample(tmp_path / "01", "pcd0100")
    make_sample(tmp_path / "01", "pcd0101")
    nested = open_cornell(tmp_path)
    assert nested.ids == ["pcd0100", "pcd0101", "pcd0200"]
    assert nested["pcd0200"].image_path == tmp_path / "02" / "pcd0200r.png"
    make_sample(tmp_path, "pcd0001")  # an image in the root too
    assert open_cornell(tmp_path).ids == ["pcd0001", "pcd0100", "pcd0101", "pcd0200"]


def test_duplicate_id_names_both_files(tmp_path):
    first = make_sample(tmp_path / "01", "pcd0100")
    second = make_sample(tmp_path / "02", "pcd0100")
    with pytest.raises(CornellFormatError) as info:
        open_cornell(tmp_path, strict=False)  # a layout error: lenient mode raises too
    assert str(first) in str(info.value) and str(second) in str(info.value)


def test_missing_cpos_names_the_image(tmp_path):
    image = make_sample(tmp_path, "pcd0001", pos=None)
    with pytest.raises(CornellFormatError, match="pcd0001cpos.txt is missing") as info:
        open_cornell(tmp_path)
    assert info.value.path == image and str(info.value).startswith(f"{image}: ")


def test_missing_cneg_means_no_negatives(tmp_path):
    make_sample(tmp_path, "pcd0001", neg=None)
    data = open_cornell(tmp_path)
    assert data["pcd0001"].neg.shape == (0, 5)
    assert data.summary.neg_rectangles == 0 and data.summary.empty_files == []


def test_summary_counts_drops_and_empty_files(tmp_path):
    make_sample(tmp_path, "pcd0001", pos=RECT + "1 1\n2 2\nnan 3\n4 4\n", neg="")
    make_sample(tmp_path, "pcd0002", pos=RECT + UP_RECT, neg="1 1\nNaN 1\n2 2\n1 2\n" + RECT)
    summary = open_cornell(tmp_path).summary
    assert (summary.images, summary.pos_rectangles, summary.pos_valid) == (2, 4, 3)
    assert summary.pos_dropped == 1
    assert (summary.neg_rectangles, summary.neg_valid, summary.neg_dropped) == (2, 1, 1)
    assert summary.empty_files == [tmp_path / "pcd0001cneg.txt"]
    assert summary.warnings == [
        f"{tmp_path / 'pcd0001cpos.txt'}:5: rectangle with a NaN corner dropped",
        f"{tmp_path / 'pcd0002cneg.txt'}:1: rectangle with a NaN corner dropped",
    ]
    report = summary.report()
    assert report.startswith(f"Cornell data at {tmp_path}\n") and "images: 2 (0 skipped)" in report
    assert "positive rectangles: 4 (3 valid, 1 dropped" in report
    assert "negative rectangles: 2 (1 valid, 1 dropped" in report
    assert str(tmp_path / "pcd0001cneg.txt") in report and summary.warnings[1] in report


def test_lenient_mode_skips_the_bad_sample_with_a_warning(tmp_path):
    make_sample(tmp_path, "pcd0001")
    make_sample(tmp_path, "pcd0002", neg=RECT + "1 2\n")
    with pytest.raises(CornellFormatError) as strict:
        open_cornell(tmp_path)
    expected = f"{tmp_path / 'pcd0002cneg.txt'}:5: incomplete rectangle: 1 corner line(s), need 4"
    assert str(strict.value) == expected
    data = open_cornell(tmp_path, strict=False)
    assert data.ids == ["pcd0001"]
    assert data.summary.skipped == ["pcd0002"] and data.summary.warnings == [expected]
    assert data.summary.images == 1 and data.summary.pos_rectangles == 1


@pytest.mark.parametrize("kind", ["cpos", "cneg"])
def test_far_corner_is_checked_against_the_png_size(tmp_path, kind):
    # 64 x 48 image: y = 61 is beyond 1.25 * 48 = 60.
    make_sample(tmp_path, "pcd0001", **{kind[1:]: "1 1\n2 1\n2 61\n1 61\n"})
    with pytest.raises(CornellFormatError, match="far outside the 64x48 image") as info:
        open_cornell(tmp_path)
    assert (info.value.path, info.value.line) == (tmp_path / f"pcd0001{kind}.txt", 3)


@pytest.mark.parametrize("mode, colour, expected", [
    ("L", 77, (77, 77, 77)),
    ("RGBA", (10, 20, 30, 40), (10, 20, 30)),
    ("RGB", (1, 2, 3), (1, 2, 3)),
])
def test_any_image_mode_loads_as_rgb_uint8(tmp_path, mode, colour, expected):
    Image.new(mode, (7, 5), colour).save(tmp_path / "pcd0001r.png")
    write(tmp_path / "pcd0001cpos.txt", "1 1\n3 1\n3 2\n1 2\n")
    pixels = open_cornell(tmp_path).load_image("pcd0001")
    assert pixels.shape == (5, 7, 3) and pixels.dtype == np.uint8 and pixels.flags.writeable
    assert (pixels == expected).all()


def test_undecodable_image_names_the_file(tmp_path):
    make_sample(tmp_path, "pcd0002")
    image = tmp_path / "pcd0001r.png"
    image.write_bytes(b"this is not a png at all")
    write(tmp_path / "pcd0001cpos.txt", RECT)
    with pytest.raises(CornellFormatError) as info:
        open_cornell(tmp_path)
    assert str(info.value).startswith(f"{image}: ") and info.value.line is None
    assert open_cornell(tmp_path, strict=False).ids == ["pcd0002"]


def test_truncated_image_is_caught_by_decode_images(tmp_path):
    image = make_sample(tmp_path, "pcd0001", size=(200, 100))
    Image.effect_noise((200, 100), 50).convert("RGB").save(image)  # noise: a large IDAT
    image.write_bytes(image.read_bytes()[:2000])  # header intact, pixel data cut
    data = open_cornell(tmp_path)  # only the header is read
    assert data["pcd0001"].image_size == (200, 100)
    with pytest.raises(CornellFormatError, match="cannot decode") as info:
        data.load_image("pcd0001")
    assert info.value.path == image
    with pytest.raises(CornellFormatError, match="cannot decode"):
        open_cornell(tmp_path, decode_images=True)


def within(seconds, call):
    """``call()``'s result or raised exception, run in a thread: a blocking open fails the
    test after ``seconds`` instead of hanging the suite."""
    outcome = []

    def run():
        try:
            outcome.append(call())
        except Exception as error:
            outcome.append(error)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        pytest.fail(f"still blocked after {seconds} s")
    return outcome[0]


def test_a_named_pipe_is_refused_without_opening_it(tmp_path):
    # Opening a FIFO blocks until something writes to it: it must be refused by its type.
    make_sample(tmp_path, "pcd0001")
    fifo = tmp_path / "pcd0002r.png"
    os.mkfifo(fifo)
    write(tmp_path / "pcd0002cpos.txt", RECT)
    for call in (lambda: open_cornell(tmp_path), lambda: list_images(tmp_path), lambda: list_images(fifo),
                 lambda: load_image(fifo)):
        error = within(10, call)
        assert isinstance(error, CornellFormatError), error
        assert str(error) == f"{fifo}: not a regular file (a named pipe)" and error.path == fifo
    lenient = within(10, lambda: open_cornell(tmp_path, strict=False))
    assert lenient.ids == ["pcd0001"] and lenient.summary.warnings == [f"{fifo}: not a regular file (a named pipe)"]


def test_root_errors_name_the_root(tmp_path):
    with pytest.raises(CornellFormatError, match="not a folder") as info:
        open_cornell(tmp_path / "nowhere")
    assert info.value.path == tmp_path / "nowhere"
    write(tmp_path / "pcd0001cpos.txt", RECT)
    with pytest.raises(CornellFormatError, match=r"no \*r.png images") as info:
        open_cornell(tmp_path)
    assert str(info.value).startswith(f"{tmp_path}: ")


def test_is_labelled_root(tmp_path):
    assert not is_labelled_root(tmp_path)
    Image.new("RGB", (8, 8)).save(tmp_path / "plain.png")
    make_sample(tmp_path / "01", "pcd0100", pos=None)  # an image without labels
    assert not is_labelled_root(tmp_path)  # a folder of plain images
    write(tmp_path / "01" / "pcd0100cpos.txt", RECT)
    assert is_labelled_root(tmp_path) and is_labelled_root(tmp_path / "01")  # nested and flat
    assert not is_labelled_root(tmp_path / "01" / "pcd0100r.png")
    assert not is_labelled_root(tmp_path / "nowhere")


def test_unknown_id_and_shared_arrays_are_guarded(tmp_path):
    make_sample(tmp_path, "pcd0001")
    data = open_cornell(tmp_path)
    with pytest.raises(KeyError, match="pcd9999"):
        data["pcd9999"]
    with pytest.raises(ValueError, match="read-only"):
        data["pcd0001"].pos[0, 0] = 5.0


# --- the real data -----------------------------------------------------------------------


def test_real_cornell_counts(cornell_root):
    data = open_cornell(cornell_root)
    assert data.ids == [f"pcd{i:04d}" for i in range(100, 200)]
    s = data.summary
    assert (s.images, s.pos_rectangles, s.pos_valid, s.pos_dropped) == (100, 476, 473, 3)
    assert (s.neg_rectangles, s.neg_valid, s.neg_dropped) == (292, 292, 0)
    assert [p.name for p in s.empty_files] == ["pcd0154cneg.txt"] and s.skipped == []
    dropped = [w.split("/")[-1] for w in s.warnings]
    assert dropped == [f"{name}: rectangle with a NaN corner dropped" for name in
                       ("pcd0132cpos.txt:9", "pcd0132cpos.txt:13", "pcd0165cpos.txt:9")]
    assert len(data["pcd0132"].pos) == 3 and len(data["pcd0165"].pos) == 2
    assert data["pcd0154"].neg.shape == (0, 5)


def test_real_cornell_projection_is_sane(cornell_root):
    data = open_cornell(cornell_root, decode_images=True)
    assert data.load_image("pcd0100").shape == (480, 640, 3)
    for sample in data:
        assert sample.image_size == (640, 480)
        for grasps in (sample.pos, sample.neg):
            x, y, w, h, theta = grasps.T
            assert (w > 0).all() and (h > 0).all()
            assert ((theta >= -90) & (theta < 90)).all()
            assert ((x >= 0) & (x < 640) & (y >= 0) & (y < 480)).all()


def test_backgrounds_folder_of_a_full_download_is_skipped(tmp_path):
    # The original download has backgrounds/pcdbXXXXr.png: tables without objects or labels.
    (tmp_path / "01").mkdir()
    (tmp_path / "backgrounds").mkdir()
    Image.new("RGB", (64, 48)).save(tmp_path / "01" / "pcd0100r.png")
    (tmp_path / "01" / "pcd0100cpos.txt").write_text("1 1\n9 1\n9 5\n1 5\n")
    Image.new("RGB", (64, 48)).save(tmp_path / "backgrounds" / "pcdb0002r.png")
    assert open_cornell(tmp_path).ids == ["pcd0100"]
