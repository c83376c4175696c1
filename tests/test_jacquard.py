"""The Jacquard layout read as a dataset root: the grasp files, the angle conversion, and the
tool's commands on it.

There is no Jacquard data here. ``jacquard_root`` writes the demo scenes (Cornell format) in
Jacquard's layout -- ``<category>/<object>/<n>_<object>_RGB.png`` and ``_grasps.txt`` -- with
their grasps converted by ``to_jacquard`` and formatted by the test itself, so that the reader
is checked against the demo's own cpos grasps.
"""

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from grasp_viz.cli import main
from grasp_viz.cornell import CornellFormatError, is_labelled_root, list_images, open_cornell, read_rectangles
from grasp_viz.geometry import angle_difference, grasps_to_corners, jaccard
from grasp_viz.jacquard import from_jacquard, read_grasps, to_jacquard, write_grasps
from grasp_viz.labels import LabelStore
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.splits import find_object_map, object_folds, read_object_map
from grasp_viz.train import TrainConfig, split_ids

GRASP_LINE = "20;25;0;20;10\n"  # centre (20, 25), opening 20 along x, jaw 10: inside 64 x 48


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text.encode())
    return path


def make_sample(folder, id, grasps=GRASP_LINE, size=(64, 48)):
    """Write ``<id>_RGB.png`` and ``<id>_grasps.txt`` (``None``: no grasps file), plus the
    mask and depth files a Jacquard folder has, as bytes no decoder reads: they must be
    ignored. Returns the image path."""
    folder.mkdir(parents=True, exist_ok=True)
    image = folder / f"{id}_RGB.png"
    Image.new("RGB", size).save(image)
    for suffix in ("_mask.png", "_perfect_depth.tiff", "_stereo_depth.tiff"):
        (folder / f"{id}{suffix}").write_bytes(b"not read")
    if grasps is not None:
        write(folder / f"{id}_grasps.txt", grasps)
    return image


def demo_objects():
    """Demo id -> (object, category), from datasets/demo/objects.txt (z.txt format)."""
    objects = {}
    for line in (DEMO_ROOT / "objects.txt").read_text().split("\n"):
        fields = line.split("#", 1)[0].split()
        if fields:
            objects[fields[0]] = (fields[1], fields[2])
    return objects


@pytest.fixture(scope="module")
def demo():
    return open_cornell(DEMO_ROOT)


@pytest.fixture(scope="module")
def jacquard_root(tmp_path_factory, demo):
    """The demo scenes as a Jacquard root; returns ``(root, demo id -> Jacquard id)``.

    ``<n>`` counts an object's views (0, 1, 2), as Jacquard numbers an object's scenes. The
    images keep the demo's 640 x 480 (Jacquard's are 1024 x 1024; the reader takes the size
    from the PNG header, so both work)."""
    root = tmp_path_factory.mktemp("jacquard")
    jacquard_id, views = {}, {}
    for id, (obj, category) in sorted(demo_objects().items()):
        n = views[obj] = views.get(obj, -1) + 1
        jacquard_id[id] = f"{n}_{obj}"
        folder = root / category / obj
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{n}_{obj}_RGB.png").write_bytes(demo[id].image_path.read_bytes())
        (folder / f"{n}_{obj}_mask.png").write_bytes(b"not read")
        rows = to_jacquard(demo[id].pos)  # (N, 5) x;y;theta;w;h
        (folder / f"{n}_{obj}_grasps.txt").write_text("".join(";".join(f"{v:.3f}" for v in row) + "\n" for row in rows))
    return root, jacquard_id


# --- the angle convention ------------------------------------------------------------------


def test_hand_worked_example():
    # Jacquard line "100;50;30;40;10": centre (100, 50), theta 30, opening w 40, jaw size h 10.
    # Jacquard's theta turns x towards y, and y points down: +30 is clockwise on screen, so
    # ours is -30. u = (cos -30, -sin -30) = (0.866, 0.5), v = (sin -30, cos -30) =
    # (-0.5, 0.866); p0 = c - 20 u - 5 v = (100 - 17.321 + 2.5, 50 - 10 - 4.330)
    # = (85.179, 35.670); p1 = p0 + 40 u = (119.821, 55.670); p2 = p1 + 10 v = (114.821, 64.330);
    # p3 = p0 + 10 v = (80.179, 44.330). The opening p0->p1 falls to the right on screen: the
    # mirror image (y -> 100 - y) of geometry.py's example (100, 50, 40, 10, +30).
    grasp = from_jacquard(np.array([[100, 50, 30, 40, 10]]))
    np.testing.assert_allclose(grasp, [[100, 50, 40, 10, -30]])
    corners = [[85.179, 35.670], [119.821, 55.670], [114.821, 64.330], [80.179, 44.330]]
    np.testing.assert_allclose(grasps_to_corners(grasp)[0], corners, atol=1e-3)
    np.testing.assert_allclose(to_jacquard(grasp), [[100, 50, 30, 40, 10]])


def test_hand_worked_example_through_a_file(tmp_path):
    grasps, dropped = read_grasps(write(tmp_path / "0_a_grasps.txt", "100;50;30;40;10\n"))
    np.testing.assert_allclose(grasps, [[100, 50, 40, 10, -30]])
    assert dropped == []


def test_angles_are_normalised_and_the_pair_are_inverses():
    # -150 in Jacquard is +150 here, the same grasp as -30; 90 is -90 (the range is [-90, 90)).
    np.testing.assert_allclose(from_jacquard(np.array([[0, 0, -150, 1, 1], [0, 0, 90, 1, 1]]))[:, 4], [-30, -90])
    rng = np.random.default_rng(0)
    grasps = np.column_stack([rng.uniform(0, 640, (50, 2)), rng.uniform(1, 80, (50, 2)), rng.uniform(-90, 90, 50)])
    np.testing.assert_allclose(from_jacquard(to_jacquard(grasps)), grasps, atol=1e-9)
    rows = grasps[:, [0, 1, 4, 2, 3]]
    np.testing.assert_allclose(to_jacquard(from_jacquard(rows)), rows, atol=1e-9)
    assert to_jacquard(grasps).shape == from_jacquard(rows).shape == (50, 5)


# --- grasp files ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad, fragment", [
    ("1;2;3;4", "expected 5 numbers 'x;y;theta;w;h', got '1;2;3;4'"),
    ("1;2;3;4;5;6", "expected 5 numbers 'x;y;theta;w;h', got '1;2;3;4;5;6'"),
    ("1 2 3 4 5", "expected 5 numbers 'x;y;theta;w;h', got '1 2 3 4 5'"),
    ("1;2;x;4;5", "not a number: 'x'"),
    ("1;2;;4;5", "not a number: ''"),
    ("1;2;3;inf;5", "infinite value: 'inf'"),
    ("1;2;3;0;5", "w and h must be positive, got w=0, h=5"),
    ("1;2;3;4;-2", "w and h must be positive, got w=4, h=-2"),
])
def test_bad_lines_are_located(tmp_path, bad, fragment):
    path = write(tmp_path / "0_a_grasps.txt", f"1;2;3;4;5\n\n{bad}\n")  # the bad one is line 3
    with pytest.raises(CornellFormatError) as info:
        read_grasps(path)
    assert str(info.value) == f"{path}:3: {fragment}"
    assert (info.value.path, info.value.line) == (path, 3)


def test_nan_grasp_is_dropped_with_its_line(tmp_path):
    make_sample(tmp_path, "0_a", grasps="1;2;3;4;5\n20;25;nan;20;10\n")
    grasps, dropped = read_grasps(tmp_path / "0_a_grasps.txt")
    np.testing.assert_allclose(grasps, [[1, 2, 4, 5, -3]])
    warning = f"{tmp_path / '0_a_grasps.txt'}:2: grasp with a NaN value dropped"
    assert dropped == [warning]
    summary = open_cornell(tmp_path).summary
    assert (summary.pos_rectangles, summary.pos_valid, summary.pos_dropped) == (2, 1, 1)
    assert summary.warnings == [warning]
    assert "positive rectangles: 2 (1 valid, 1 dropped for NaN values)" in summary.report()


def test_crlf_blank_lines_and_duplicate_jaw_sizes_are_kept(tmp_path):
    # Jacquard repeats a grasp once per jaw size (the first line is the default size): all stay.
    path = write(tmp_path / "0_a_grasps.txt", "20;25;0;20;10\r\n20;25;0;20;5\r\n\r\n 20 ; 25 ; 0 ; 20 ; 2 \r\n")
    grasps, _ = read_grasps(path)
    np.testing.assert_allclose(grasps, [[20, 25, 20, 10, 0], [20, 25, 20, 5, 0], [20, 25, 20, 2, 0]])


def test_empty_file_is_an_image_with_no_grasps(tmp_path):
    make_sample(tmp_path, "0_a", grasps="")
    data = open_cornell(tmp_path)
    assert data["0_a"].pos.shape == (0, 5)
    assert data.summary.empty_files == [tmp_path / "0_a_grasps.txt"]


def test_write_then_read_round_trip(tmp_path):
    grasps = np.array([[100.1234, 50.5, 40.25, 10.125, -30.0625], [3, 4, 5, 6, -90], [7, 8, 9, 10, 89.5]])
    write_grasps(tmp_path / "0_a_grasps.txt", grasps)
    lines = (tmp_path / "0_a_grasps.txt").read_text().split("\n")
    assert lines[0] == "100.123;50.500;30.062;40.250;10.125" and lines[-1] == ""
    back, _ = read_grasps(tmp_path / "0_a_grasps.txt")
    np.testing.assert_allclose(back, grasps, atol=1e-3)
    for bad in ([[1, 2, np.nan, 4, 0]], [[1, 2, 0, 4, 0]]):
        with pytest.raises(ValueError, match="cannot be read back"):
            write_grasps(tmp_path / "bad.txt", bad)


def test_grasp_far_outside_the_image_is_refused(tmp_path):
    # 64 x 48: a centre at y = 100 puts every corner beyond 1.25 * 48 = 60.
    make_sample(tmp_path, "0_a", grasps=GRASP_LINE + "32;100;0;10;4\n")
    with pytest.raises(CornellFormatError, match="far outside the 64x48 image") as info:
        open_cornell(tmp_path)
    assert (info.value.path, info.value.line) == (tmp_path / "0_a_grasps.txt", 2)


# --- the layout ----------------------------------------------------------------------------


def test_samples_are_found_flat_and_one_or_two_levels_down_but_not_hidden(tmp_path):
    make_sample(tmp_path, "0_flat")
    make_sample(tmp_path / "obj", "1_obj")
    deep = make_sample(tmp_path / "cat" / "obj2", "2_obj2")
    make_sample(tmp_path / ".cache" / "obj3", "3_obj3")  # hidden folder: skipped
    (tmp_path / "obj" / "._1_obj_RGB.png").write_bytes(b"macOS metadata")  # hidden file: skipped
    data = open_cornell(tmp_path)
    assert data.ids == ["0_flat", "1_obj", "2_obj2"]
    sample = data["2_obj2"]
    assert sample.image_path == deep and sample.pos_path == deep.with_name("2_obj2_grasps.txt")
    assert sample.image_size == (64, 48) and sample.neg.shape == (0, 5) and not sample.neg_path.exists()
    np.testing.assert_allclose(sample.pos, [[20, 25, 20, 10, 0]])
    assert data.summary.report().startswith(f"Jacquard data at {tmp_path}\n  images: 3 (0 skipped)")


def test_missing_grasps_file_names_the_image_and_lenient_skips_it(tmp_path):
    make_sample(tmp_path / "a", "0_a")
    image = make_sample(tmp_path / "b", "0_b", grasps=None)
    with pytest.raises(CornellFormatError, match="its label file 0_b_grasps.txt is missing") as info:
        open_cornell(tmp_path)
    assert info.value.path == image
    data = open_cornell(tmp_path, strict=False)
    assert data.ids == ["0_a"] and data.summary.skipped == ["0_b"]
    assert data.summary.warnings == [str(info.value)]


def test_duplicate_id_names_both_files(tmp_path):
    first = make_sample(tmp_path / "one" / "a", "0_a")
    second = make_sample(tmp_path / "two" / "a", "0_a")
    with pytest.raises(CornellFormatError) as info:
        open_cornell(tmp_path, strict=False)  # a layout error: lenient mode raises too
    assert str(first) in str(info.value) and str(second) in str(info.value)


def test_grasps_without_images_is_an_error_naming_the_root(tmp_path):
    write(tmp_path / "a" / "0_a_grasps.txt", GRASP_LINE)
    with pytest.raises(CornellFormatError, match=r"no \*_RGB.png images") as info:
        open_cornell(tmp_path)
    assert info.value.path == tmp_path


def test_a_root_with_cornell_and_jacquard_files_is_an_error(tmp_path):
    make_sample(tmp_path / "jacquard" / "a", "0_a")
    Image.new("RGB", (64, 48)).save(tmp_path / "pcd0001r.png")
    write(tmp_path / "pcd0001cpos.txt", "10 20\n30 20\n30 30\n10 30\n")
    for strict in (True, False):
        with pytest.raises(CornellFormatError, match="both Cornell .* and Jacquard .* files") as info:
            open_cornell(tmp_path, strict=strict)
        assert info.value.path == tmp_path and "pcd0001" in str(info.value) and "0_a_" in str(info.value)


def test_is_labelled_root_and_list_images(tmp_path):
    assert not is_labelled_root(tmp_path)
    (tmp_path / ".hidden").mkdir()
    write(tmp_path / ".hidden" / "0_a_grasps.txt", GRASP_LINE)
    assert not is_labelled_root(tmp_path)
    image = make_sample(tmp_path / "cat" / "a", "0_a")
    assert is_labelled_root(tmp_path) and is_labelled_root(str(tmp_path))
    assert not is_labelled_root(image) and not is_labelled_root(tmp_path / "nowhere")
    assert list_images(tmp_path) == [image]  # the RGB images, not the masks


# --- the demo scenes as a Jacquard root ------------------------------------------------------


def test_demo_scenes_read_back_from_jacquard_files(jacquard_root, demo):
    root, jacquard_id = jacquard_root
    data = open_cornell(root)
    assert data.ids == sorted(jacquard_id.values())
    for id, jid in jacquard_id.items():
        ours, theirs = demo[id].pos, data[jid].pos
        assert theirs.shape == ours.shape
        np.testing.assert_allclose(theirs[:, :4], ours[:, :4], atol=1e-3)
        assert angle_difference(theirs[:, 4], ours[:, 4]).max() < 1e-3
        np.testing.assert_allclose(grasps_to_corners(theirs), grasps_to_corners(ours), atol=2e-3)
        assert np.diag(jaccard(theirs, ours)).min() > 0.999
        sample = data[jid]
        assert sample.image_size == demo[id].image_size == (640, 480)
        assert sample.neg.shape == (0, 5) and not sample.neg_path.exists()
        assert sample.pos_path.name == f"{jid}_grasps.txt"
    assert (data.load_image("0_obj000") == demo.load_image("pcd0000")).all()
    summary = data.summary
    total = sum(len(s.pos) for s in demo)
    assert (summary.images, summary.pos_rectangles, summary.pos_valid, summary.pos_dropped) == (30, total, total, 0)
    assert (summary.neg_rectangles, summary.skipped, summary.warnings) == (0, [], [])


def test_object_map_from_the_ids_and_object_folds_keep_objects_whole(jacquard_root):
    root, jacquard_id = jacquard_root
    assert find_object_map(root) == root  # no map file: the ids carry the objects
    object_of = read_object_map(find_object_map(root))
    assert object_of == {jid: jid.split("_", 1)[1] for jid in jacquard_id.values()}
    assert object_of["2_obj004"] == "obj004" and len(set(object_of.values())) == 10
    ids = open_cornell(root).ids
    folds = object_folds(ids, object_of, k=5, seed=0)
    fold_of = {object_of[i]: f for f, fold in enumerate(folds) for i in fold}
    assert all(fold_of[object_of[i]] == f for f, fold in enumerate(folds) for i in fold)
    assert sorted(len(f) for f in folds) == [6] * 5
    # train.split_ids, as `train --split object` and `eval --split object` call it
    train, val, test = split_ids(TrainConfig(dataset=root, split="object", fold=0, val_fraction=0.25), ids)
    objects = [{object_of[i] for i in part} for part in (train, val, test)]
    assert sorted(train + val + test) == ids and test == folds[0]
    assert not (objects[0] & objects[1] or objects[0] & objects[2] or objects[1] & objects[2])


def test_object_map_of_a_folder_that_is_no_jacquard_root(tmp_path):
    with pytest.raises(FileNotFoundError, match="no object map"):
        find_object_map(tmp_path)
    with pytest.raises(CornellFormatError, match=r"no \*_RGB.png images"):
        read_object_map(tmp_path)
    image = make_sample(tmp_path, "scene")  # not '<n>_<object>'
    with pytest.raises(CornellFormatError, match="not a Jacquard id") as info:
        read_object_map(tmp_path)
    assert info.value.path == image


def test_label_store_adds_and_exports_on_a_jacquard_root(jacquard_root, tmp_path):
    root, _ = jacquard_root
    data = open_cornell(root)
    store = LabelStore(tmp_path / "labels", data)
    id = "1_obj003"
    added = [320.0, 240.0, 60.0, 20.0, 15.0]
    store.add(id, added)
    np.testing.assert_allclose(store.corrected(id), np.vstack([data[id].pos, [added]]))
    out = store.export_cornell(tmp_path / "export")
    exported, _ = read_rectangles(out / f"{id}cpos.txt")
    np.testing.assert_allclose(exported, store.corrected(id), atol=2e-3)
    assert sorted(p.name for p in out.glob("*cpos.txt")) == sorted(f"{i}cpos.txt" for i in data.ids)


def test_export_of_a_jacquard_root_reads_back_as_cornell(jacquard_root, tmp_path):
    root, _ = jacquard_root
    data = open_cornell(root)
    out = LabelStore(tmp_path / "labels", data).export_cornell(tmp_path / "export")
    assert open_cornell(out).ids == data.ids


def test_cli_data_prints_the_summary_and_writes_object_splits(jacquard_root, demo, tmp_path, capsys):
    root, _ = jacquard_root
    out = subprocess.run([sys.executable, "-m", "grasp_viz.cli", "data", str(root)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    total = sum(len(s.pos) for s in demo)
    assert out.stdout.startswith(f"Jacquard data at {root}\n  images: 30 (0 skipped)\n")
    assert f"positive rectangles: {total} ({total} valid, 0 dropped" in out.stdout
    assert main(["data", str(root), "--splits", str(tmp_path), "--name", "jq"]) == 0
    assert "no object-wise split" not in capsys.readouterr().out
    assert (tmp_path / "jq-object-5fold-seed0.txt").is_file()


def test_cli_eval_scores_the_jacquard_root_as_the_demo(jacquard_root):
    root, _ = jacquard_root

    def tables(dataset):  # the score lines: the same images and grasps give the same scores
        out = subprocess.run([sys.executable, "-m", "grasp_viz.cli", "eval", "--dataset", str(dataset)],
                             capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return [line for line in out.stdout.split("\n") if not line.startswith("failures")]

    jacquard = tables(root)
    assert jacquard[0].startswith("images: 30   top-1 accuracy")
    assert jacquard == tables(DEMO_ROOT)


def test_the_app_shows_a_jacquard_roots_labels_and_edits_them(jacquard_root, tmp_path):
    from grasp_viz.labels import LabelStore
    from grasp_viz.session import Session, open_entries

    root, _ = jacquard_root
    entries = open_entries(root)
    data = open_cornell(root)
    assert all(e.pos is not None for e in entries) and [e.id for e in entries] == data.ids
    from apptools import raw_tabs, running, untrained_detector, wait_for

    store = LabelStore(tmp_path / "labels", data)
    with running(Session(entries, untrained_detector(), labels=store)) as app, raw_tabs(app, 1) as (tab,):
        assert len(tab.drawn["gt_pos"][1]) == len(data[entries[0].id].pos)
        app.edit.apply(tab.client.client_id, lambda s, id: s.add(id, [320.0, 240.0, 60.0, 20.0, 15.0]))
        wait_for(lambda: len(tab.labels) == len(data[entries[0].id].pos) + 1, what="the added label drawn")
