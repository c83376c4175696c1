import os

import pytest

from grasp_viz.cornell import CornellFormatError, open_cornell
from grasp_viz.splits import (
    find_object_map,
    image_folds,
    object_folds,
    read_object_map,
    read_split,
    write_split,
)

IDS = [f"pcd{i:04d}" for i in range(100, 200)]


def write(path, text):
    path.write_text(text)
    return path


# --- the object map ----------------------------------------------------------------------

Z_TXT = """\
# made by hand
pcd0100 obj1 box

100 obj1 box
0100 obj1 box
101 obj2 mug with handle   # extra fields and a comment
pcd0102 obj2 mug
pcd0102 obj2 mug
"""


def test_object_map_normalises_ids_and_tolerates_repeats(tmp_path):
    assert read_object_map(write(tmp_path / "z.txt", Z_TXT)) == {
        "pcd0100": "obj1", "pcd0101": "obj2", "pcd0102": "obj2"}


def test_object_map_conflict_names_both_lines(tmp_path):
    path = write(tmp_path / "z.txt", Z_TXT + "\n0100 obj3 cup\n")  # line 10
    with pytest.raises(CornellFormatError) as info:
        read_object_map(path)
    assert str(info.value) == f"{path}:10: pcd0100 is object obj3 here but obj1 on line 2"


@pytest.mark.parametrize("bad, fragment", [("pcd0103\n", "expected 'image_id object_id"),
                                           ("img7 obj1 box\n", "not an image id: 'img7'"),
                                           ("0103a obj1 box\n", "not an image id: '0103a'")])
def test_object_map_malformed_line(tmp_path, bad, fragment):
    path = write(tmp_path / "z.txt", Z_TXT + bad)  # line 9
    with pytest.raises(CornellFormatError, match=fragment) as info:
        read_object_map(path)
    assert str(info.value).startswith(f"{path}:9: ")


def test_find_object_map(tmp_path, cornell_root):
    assert find_object_map(cornell_root) == cornell_root / "objects-01.txt"
    with pytest.raises(FileNotFoundError, match="no object map"):
        find_object_map(tmp_path)
    (tmp_path / "processedData").mkdir()
    z = write(tmp_path / "processedData" / "z.txt", Z_TXT)
    assert find_object_map(tmp_path) == z
    z = write(tmp_path / "z.txt", Z_TXT)
    assert find_object_map(tmp_path) == z  # the root's before processedData's
    objects = write(tmp_path / "objects.txt", Z_TXT)
    assert find_object_map(tmp_path) == objects


def test_object_map_of_a_jacquard_root_comes_from_its_ids(tmp_path):
    # Only the names matter: <n>_<object>_RGB.png, the object name may hold "_".
    for name in ("cat/1a2b/0_1a2b_RGB.png", "cat/1a2b/1_1a2b_RGB.png", "0_ff_00_RGB.png"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    assert find_object_map(tmp_path) == tmp_path
    assert read_object_map(tmp_path) == {"0_1a2b": "1a2b", "1_1a2b": "1a2b", "0_ff_00": "ff_00"}
    objects = write(tmp_path / "objects.txt", Z_TXT)
    assert find_object_map(tmp_path) == objects  # a map file, when there is one, wins


# --- folds -------------------------------------------------------------------------------


def test_image_folds_cover_every_id_once_with_sizes_within_one():
    for n, sizes in ((100, [20] * 5), (103, [21, 21, 21, 20, 20]), (7, [3, 2, 2])):
        ids = [f"pcd{i:04d}" for i in range(n)]
        folds = image_folds(ids, k=len(sizes), seed=3)
        assert [len(f) for f in folds] == sizes
        assert sorted(i for f in folds for i in f) == ids
        assert all(f == sorted(f) for f in folds)


def test_image_folds_are_seeded_and_ignore_input_order():
    folds = image_folds(IDS, seed=0)
    assert image_folds(list(reversed(IDS)), seed=0) == folds
    assert image_folds(IDS, seed=1) != folds


def test_object_folds_hand_worked():
    # Objects A: 3 images, B and C: 2, D: 1; k = 2. Largest first into the smallest fold:
    # A -> fold 0 (3); B -> fold 1 (2); C -> fold 1 (4); D -> fold 0 (4). B and C tie in
    # size, so whichever the shuffle puts first, the answer is the same for every seed.
    object_of = {"a1": "A", "a2": "A", "a3": "A", "b1": "B", "b2": "B",
                 "c1": "C", "c2": "C", "d1": "D"}
    for seed in range(5):
        folds = object_folds(sorted(object_of), object_of, k=2, seed=seed)
        assert folds == [["a1", "a2", "a3", "d1"], ["b1", "b2", "c1", "c2"]]


def test_object_folds_on_objects_01(cornell_root):
    object_of = read_object_map(cornell_root / "objects-01.txt")
    assert sorted(object_of) == open_cornell(cornell_root).ids == IDS
    folds = object_folds(IDS, object_of, k=5, seed=0)
    assert sorted(i for f in folds for i in f) == IDS
    fold_of_object = {}
    for index, fold in enumerate(folds):
        for i in fold:
            assert fold_of_object.setdefault(object_of[i], index) == index, f"{i} straddles"
    # 23 objects of 4 images, two of 3, one of 2. The fours go first, 5-5-5-4-4 of them:
    # 20, 20, 20, 16, 16; the threes lift both 16s to 19; the two lifts one 19 to 21.
    assert sorted(len(f) for f in folds) == [19, 20, 20, 20, 21]
    assert len(fold_of_object) == 26


def test_object_folds_are_seeded():
    object_of = {i: f"obj{int(i[3:]) // 4}" for i in IDS}  # 25 objects of 4 images
    folds = object_folds(IDS, object_of, seed=0)
    assert object_folds(list(reversed(IDS)), object_of, seed=0) == folds
    assert object_folds(IDS, object_of, seed=1) != folds
    assert [len(f) for f in folds] == [20] * 5


def test_fold_errors():
    with pytest.raises(ValueError, match="without an object, first pcd0101"):
        object_folds(IDS[:3], {"pcd0100": "A", "pcd0102": "B"}, k=2)
    with pytest.raises(ValueError, match="number of objects, 1"):
        object_folds(IDS[:3], dict.fromkeys(IDS[:3], "A"), k=2)
    with pytest.raises(ValueError, match="number of images, 3"):
        image_folds(IDS[:3], k=4)
    with pytest.raises(ValueError, match="pcd0100 is given twice"):
        image_folds(IDS[:3] + IDS[:1], k=2)


# --- split files -------------------------------------------------------------------------


def test_split_round_trip(tmp_path):
    folds = object_folds(IDS, {i: i[:6] for i in IDS}, k=5, seed=7)  # objects of 10 images
    path = tmp_path / "split.txt"
    write_split(path, folds, comment="object folds, k=5, seed=7")
    assert read_split(path) == folds
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# grasp-viz split: 5 folds, 100 images", "# object folds, k=5, seed=7"]
    assert lines[2] == f"pcd0100 {next(f for f, fold in enumerate(folds) if 'pcd0100' in fold)}"
    assert os.listdir(tmp_path) == ["split.txt"]


@pytest.mark.parametrize("bad, line, fragment", [
    ("pcd0103\n", 4, "expected '<image id> <fold>'"),
    ("pcd0103 1 2\n", 4, "expected '<image id> <fold>'"),
    ("pcd0103 -1\n", 4, "expected '<image id> <fold>'"),
    ("pcd0103 x\n", 4, "expected '<image id> <fold>'"),
    ("\npcd0100 1\n", 5, "pcd0100 is listed twice, first on line 2"),
    ("pcd0103 3\n", None, "fold 2 has no image"),
])
def test_read_split_rejects_bad_files(tmp_path, bad, line, fragment):
    path = write(tmp_path / "split.txt", "# k=2\npcd0100 0\npcd0101 1\n" + bad)
    with pytest.raises(CornellFormatError, match=fragment) as info:
        read_split(path)
    assert info.value.line == line and info.value.path == path


def test_write_split_rejects_folds_it_cannot_hold(tmp_path):
    with pytest.raises(ValueError, match="pcd0100 is twice, in folds 0 and 1"):
        write_split(tmp_path / "s.txt", [["pcd0100"], ["pcd0100", "pcd0101"]])
    with pytest.raises(ValueError, match="pcd0101 is twice, in folds 1 and 1"):
        write_split(tmp_path / "s.txt", [["pcd0100"], ["pcd0101", "pcd0101"]])
    with pytest.raises(ValueError, match="fold 1 is empty"):
        write_split(tmp_path / "s.txt", [["pcd0100"], []])
    assert not (tmp_path / "s.txt").exists()


@pytest.mark.parametrize("kind", ["image", "object"])
def test_committed_demo_split_files_are_what_the_code_makes(kind):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.paths import DATASETS_DIR, DEMO_ROOT

    ids = open_cornell(DEMO_ROOT).ids
    expected = (image_folds(ids, 5, 0) if kind == "image"
                else object_folds(ids, read_object_map(DEMO_ROOT / "objects.txt"), 5, 0))
    assert read_split(DATASETS_DIR / "splits" / f"demo-{kind}-5fold-seed0.txt") == expected


def test_committed_cornell_split_files_are_what_the_code_makes(cornell_root):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.paths import DATASETS_DIR

    ids = open_cornell(cornell_root).ids
    objects = read_object_map(cornell_root / "objects-01.txt")
    assert read_split(DATASETS_DIR / "splits" / "cornell01-image-5fold-seed0.txt") == image_folds(ids, 5, 0)
    assert read_split(DATASETS_DIR / "splits" / "cornell01-object-5fold-seed0.txt") == object_folds(ids, objects, 5, 0)
