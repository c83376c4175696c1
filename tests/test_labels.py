import hashlib
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from grasp_viz.cornell import CornellFormatError, open_cornell
from grasp_viz.labels import Conflict, LabelStore, default_labels_dir
from grasp_viz.paths import DEMO_ROOT

DATA = open_cornell(DEMO_ROOT)
GRASP = [320.0, 240.0, 40.0, 18.0, 30.0]


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_add_remove_and_provenance_leave_the_dataset_untouched(tmp_path):
    store = LabelStore(tmp_path, DATA)
    before = digest(DATA["pcd0000"].pos_path)
    n = len(DATA["pcd0000"].pos)
    r1 = store.add("pcd0000", GRASP).revision
    r2 = store.add("pcd0000", [300, 200, 30, 15, -10], source="accepted", model="v1", score=0.9).revision
    labels = store.labels("pcd0000")
    assert (r1, r2) == (1, 2) and len(labels) == n + 2
    assert [l.source for l in labels[-2:]] == ["added", "accepted"]
    assert labels[-1].model == "v1" and labels[-1].score == pytest.approx(0.9) and labels[-1].time
    store.remove("pcd0000", labels[0])  # an original marked wrong
    store.remove("pcd0000", store.labels("pcd0000")[-2])  # the added one deleted
    after = store.labels("pcd0000")
    assert len(after) == n and [l.source for l in after].count("original") == n - 1
    assert after[-1].source == "accepted"
    np.testing.assert_allclose(store.corrected("pcd0000")[:n - 1], DATA["pcd0000"].pos[1:])
    assert digest(DATA["pcd0000"].pos_path) == before
    assert json.loads((tmp_path / "pcd0000.json").read_text())["removed"][0]["index"] == 0


def test_two_tabs_editing_one_label_never_overwrite_each_other(tmp_path):
    store = LabelStore(tmp_path, DATA)
    store.add("pcd0001", GRASP)
    seen = store.labels("pcd0001")[-1]  # both tabs show this addition
    store.replace("pcd0001", seen, [321, 241, 40, 18, 30])  # tab A moves it
    with pytest.raises(Conflict, match="pcd0001: label a1 was changed"):
        store.remove("pcd0001", seen)  # tab B's delete of what it saw is refused
    store.add("pcd0001", [100, 100, 30, 15, 0])  # an edit of another label never conflicts
    assert [l.source for l in store.labels("pcd0001")].count("added") == 2
    np.testing.assert_allclose(store.labels("pcd0001")[-2].grasp, [321, 241, 40, 18, 30])


def test_undo_takes_back_only_its_own_change(tmp_path):
    store = LabelStore(tmp_path, DATA)
    n = len(DATA["pcd0001"].pos)
    mine = store.add("pcd0001", GRASP)  # tab A
    theirs = store.add("pcd0001", [100, 100, 30, 15, 0])  # tab B, after it
    undone = store.undo(mine)  # A's undo
    labels = store.labels("pcd0001")
    assert len(labels) == n + 1 and labels[-1].uid == theirs.slots[0][0]
    store.undo(undone)  # A's redo: its label is back, under its own uid
    assert [l.uid for l in store.labels("pcd0001")[n:]] == [theirs.slots[0][0], mine.slots[0][0]]
    # an undo of a label that another tab changed since is refused, and changes nothing
    moved = store.replace("pcd0001", store.labels("pcd0001")[-1], [330, 250, 40, 18, 30])
    before = store.read("pcd0001")
    with pytest.raises(Conflict):
        store.undo(mine)
    assert store.read("pcd0001") == before
    store.undo(moved)
    np.testing.assert_allclose(store.labels("pcd0001")[-1].grasp, GRASP)


def test_uids_are_stable_across_deletes_and_never_reused(tmp_path):
    store = LabelStore(tmp_path, DATA)
    uids = [store.add("pcd0001", [200 + 10 * i, 200, 30, 15, 0]).slots[0][0] for i in range(3)]
    assert uids == ["a1", "a2", "a3"]
    store.remove("pcd0001", store.labels("pcd0001")[0])  # an original: its uid is its row
    store.remove("pcd0001", next(l for l in store.labels("pcd0001") if l.uid == "a2"))
    labels = {l.uid: l for l in store.labels("pcd0001")}
    assert "o0" not in labels and "a2" not in labels and {"a1", "a3", "o1"} <= set(labels)
    np.testing.assert_allclose(labels["a3"].grasp, [220, 200, 30, 15, 0])
    assert store.add("pcd0001", GRASP).slots[0][0] == "a4"


def test_files_of_earlier_versions_read_with_uids_in_order(tmp_path):
    store = LabelStore(tmp_path, DATA)
    (tmp_path / "pcd0001.json").write_text(json.dumps({
        "id": "pcd0001", "revision": 2, "added": [{"grasp": GRASP, "source": "added", "time": "t"}],
        "removed": [{"index": 1, "grasp": [1, 2, 3, 4, 5], "time": "t"}], "rejected": [[300, 200, 30, 15, 0]]}))
    data = store.read("pcd0001")
    assert [e["uid"] for e in data["added"]] == ["a1"] and data["rejected"][0]["uid"] == "r2"
    assert data["removed"][0]["uid"] == "o1" and store.read("pcd0001") == data
    assert store.add("pcd0001", [300, 210, 30, 15, 0]).slots[0][0] == "a3"


def test_concurrent_writers_lose_nothing(tmp_path):
    store = LabelStore(tmp_path, DATA)
    threads = [threading.Thread(target=lambda k=k: [store.add("pcd0002", [200 + k, 200 + i, 30, 15, 0])
                                                     for i in range(15)]) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.read("pcd0002")["revision"] == 30 and len(store.read("pcd0002")["added"]) == 30


def test_a_corrupt_corrections_file_is_a_clear_error_and_originals_still_load(tmp_path):
    store = LabelStore(tmp_path, DATA)
    store.add("pcd0003", GRASP)
    (tmp_path / "pcd0003.json").write_text('{"id": "pcd0003", "revision": 1, "added": [{"gra')
    with pytest.raises(CornellFormatError, match="pcd0003.json: corrupt corrections file"):
        store.labels("pcd0003")
    assert len(DATA["pcd0003"].pos) > 0 and len(store.labels("pcd0004")) == len(DATA["pcd0004"].pos)


WRITER = """
import sys
from grasp_viz.cornell import open_cornell
from grasp_viz.labels import LabelStore
store = LabelStore(sys.argv[1], open_cornell(sys.argv[2]))
for i in range(int(sys.argv[3])):
    change = store.add("pcd0005", [100 + i % 300, 100 + i // 300, 30, 15, 0])
    print(change.slots[0][0], flush=True)  # acknowledged: on disk
"""


def writer(directory, count=100000):
    return subprocess.Popen([sys.executable, "-c", WRITER, str(directory), str(DEMO_ROOT), str(count)],
                            stdout=subprocess.PIPE, text=True)


def test_kill_9_in_the_middle_of_saving_loses_nothing_acknowledged(tmp_path):
    """Fault injection: 10 writers killed (SIGKILL) at varying points of their saves."""
    acknowledged = set()
    for kill in range(10):
        proc = writer(tmp_path)
        for n, line in enumerate(proc.stdout):
            acknowledged.add(line.strip())
            if n >= 5 + 3 * kill:  # a different moment each time
                break
        proc.kill()  # SIGKILL, mid-write as likely as not
        proc.wait()
        data = LabelStore(tmp_path, DATA).read("pcd0005")  # readable, never torn
        assert acknowledged <= {e["uid"] for e in data["added"]}
    assert not list(tmp_path.glob(".*.tmp"))  # opening the store removed killed saves' temp files


def test_two_processes_on_one_folder_lose_no_edit(tmp_path):
    procs = [writer(tmp_path, 150) for _ in range(2)]
    acknowledged = [uid.strip() for proc in procs for uid in proc.stdout]
    assert all(proc.wait() == 0 for proc in procs)
    data = LabelStore(tmp_path, DATA).read("pcd0005")
    assert len(acknowledged) == 300 and len(set(acknowledged)) == 300
    assert {e["uid"] for e in data["added"]} == set(acknowledged) and data["revision"] == 300


def test_orphaned_temp_files_are_removed_on_open(tmp_path):
    LabelStore(tmp_path, DATA).add("pcd0005", GRASP)
    orphan = tmp_path / ".pcd0005.json.0123abcd.tmp"
    orphan.write_text('{"id": "pcd0005", "rev')
    LabelStore(tmp_path, DATA)
    assert not orphan.exists() and LabelStore(tmp_path, DATA).read("pcd0005")["revision"] == 1


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a full file system: a 256 KiB tmpfs, filled up (we run as root here and
    in CI); where mounting is not allowed, a stubbed fsync that fails as a full disk does."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True).returncode:
        import errno
        import os

        real = os.fsync

        def fsync(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        yield disk, lambda: setattr(os, "fsync", fsync), lambda: setattr(os, "fsync", real)
        os.fsync = real
        return

    def fill():
        try:
            with open(disk / "filler", "wb") as f:
                while True:
                    f.write(b"x" * 4096)
                    f.flush()
        except OSError as error:
            assert error.errno == 28
    try:
        yield disk, fill, lambda: (disk / "filler").unlink(missing_ok=True)
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_a_full_disk_refuses_the_save_and_keeps_what_was_saved(full_disk):
    disk, fill, free = full_disk
    store = LabelStore(disk / "labels", DATA)
    store.add("pcd0005", GRASP)
    before = store.read("pcd0005")
    fill()
    with pytest.raises(OSError) as error:
        store.add("pcd0005", [200, 200, 30, 15, 0])
    assert error.value.errno == 28  # ENOSPC, for the app to say
    assert store.read("pcd0005") == before and not list((disk / "labels").glob(".*.tmp"))
    free()
    assert store.add("pcd0005", [200, 200, 30, 15, 0]).revision == 2


def test_labels_under_a_file_is_an_os_error_not_a_lost_edit(tmp_path):
    (tmp_path / "file").write_text("x")
    store = LabelStore(tmp_path / "file" / "labels", DATA)
    assert store.labels("pcd0005")  # reading works: the originals
    with pytest.raises(OSError):
        store.add("pcd0005", GRASP)


TAMPERED = {
    "a list": "[]",
    "null": "null",
    "a string": '"x"',
    "deep nesting": "[" * 100000 + "]" * 100000,
    "a string grasp": '{"id": "pcd0003", "revision": 1, "added": [{"grasp": "abc", "source": "added"}]}',
    "a NaN in a grasp": '{"id": "pcd0003", "revision": 1, "added": [{"grasp": [NaN, 1, 2, 3, 4], "source": "added"}]}',
    "a grasp outside the image": '{"id": "pcd0003", "revision": 1, "added": [{"grasp": [5000, 1, 20, 10, 4], "source": "added"}]}',
    "a string index": '{"id": "pcd0003", "revision": 1, "removed": [{"index": "0", "grasp": [1, 2, 3, 4, 5]}]}',
    "an index past the rows": '{"id": "pcd0003", "revision": 1, "removed": [{"index": 999, "grasp": [1, 2, 3, 4, 5]}]}',
    "a boolean revision": '{"id": "pcd0003", "revision": true}',
    "added as an object": '{"id": "pcd0003", "revision": 1, "added": {}}',
    "a duplicate uid": '{"id": "pcd0003", "revision": 1, "added": [{"uid": "a1", "grasp": [320, 240, 30, 15, 0], '
                       '"source": "added"}, {"uid": "a1", "grasp": [320, 240, 30, 15, 0], "source": "added"}]}',
    "bad bytes": b"\xff\xfe{".decode("latin-1"),
}


@pytest.mark.parametrize("case", sorted(TAMPERED) + ["a folder"])
def test_a_tampered_store_file_is_one_clear_error_naming_it(tmp_path, case):
    store = LabelStore(tmp_path, DATA)
    path = tmp_path / "pcd0003.json"
    if case == "a folder":
        path.mkdir()
    else:
        path.write_bytes(TAMPERED[case].encode("latin-1"))
    for call in (store.read, store.labels, store.corrected, store.rejected, lambda id: store.add(id, GRASP)):
        with pytest.raises(CornellFormatError, match="pcd0003.json: corrupt corrections file"):
            call("pcd0003")
    assert len(store.labels("pcd0004")) == len(DATA["pcd0004"].pos)  # the other images still work


@pytest.mark.parametrize("grasp, why", [
    ([320, 240, float("nan"), 15, 0], "finite"),
    ([320, 240, 40, -1, 0], "positive"),
    ([900, 240, 40, 15, 0], "outside the 640x480 image"),
    ([630, 240, 400, 15, 0], "reaches far outside"),
])
def test_every_way_in_checks_the_grasp(tmp_path, grasp, why):
    store = LabelStore(tmp_path, DATA)
    store.add("pcd0003", GRASP)
    added = store.labels("pcd0003")[-1]
    for call in (lambda: store.add("pcd0003", grasp), lambda: store.add_many("pcd0003", [grasp], [0.9], "v1"),
                 lambda: store.replace("pcd0003", added, grasp), lambda: store.replace("pcd0003", store.labels("pcd0003")[0], grasp),
                 lambda: store.reject("pcd0003", grasp)):
        with pytest.raises(ValueError, match=why):
            call()
    assert store.read("pcd0003")["revision"] == 1
    # a grasp at the edge, as the check allows, exports to a set that reads back
    store.add("pcd0003", [639, 479, 60, 20, 45])
    exported = open_cornell(store.export_cornell(tmp_path / "export"))
    np.testing.assert_allclose(exported["pcd0003"].pos[-1], [639, 479, 60, 20, 45], atol=1e-3)


def test_export_cornell_and_json(tmp_path):
    store = LabelStore(tmp_path / "labels", DATA)
    store.add("pcd0006", GRASP, source="accepted", model="v2", score=0.8)
    store.remove("pcd0007", store.labels("pcd0007")[0])
    exported = open_cornell(store.export_cornell(tmp_path / "export"))
    assert exported.ids == DATA.ids
    np.testing.assert_allclose(exported["pcd0006"].pos[-1], GRASP, atol=1e-3)
    assert len(exported["pcd0007"].pos) == len(DATA["pcd0007"].pos) - 1
    np.testing.assert_allclose(exported["pcd0008"].neg, DATA["pcd0008"].neg, atol=1e-3)
    j = store.export_json()
    sources = [l["source"] for i in j["images"] if i["id"] == "pcd0006" for l in i["labels"]]
    assert sources[-1] == "accepted" and set(sources[:-1]) == {"original"}
    with pytest.raises(ValueError, match="not over the dataset"):
        store.export_cornell(DEMO_ROOT)
    import io
    import zipfile

    archive = zipfile.ZipFile(io.BytesIO(store.export_zip()))
    assert len(archive.namelist()) == 2 * len(DATA)
    assert archive.read("pcd0006cpos.txt") == (tmp_path / "export" / "pcd0006cpos.txt").read_bytes()


def test_default_labels_dir_is_outside_the_dataset(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    d = default_labels_dir(DEMO_ROOT)
    assert d.parent == tmp_path / "grasp-viz" / "labels" and d.name.startswith("demo-")
    with pytest.raises(ValueError, match="must not be the dataset"):
        LabelStore(DEMO_ROOT, DATA)


def test_training_reads_the_corrected_positives(tmp_path):
    from grasp_viz.data import cornell_items
    from grasp_viz.train import TrainConfig, train

    store = LabelStore(tmp_path / "labels", DATA)
    for label in store.labels("pcd0009"):
        store.remove("pcd0009", label)
    store.add("pcd0009", GRASP)
    (item,) = cornell_items(DATA, ["pcd0009"], store)
    np.testing.assert_allclose(item.grasps, [GRASP])
    cfg = TrainConfig(rerank=False, labels=tmp_path / "labels", iterations=1, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0, progress=False, eval_every=5, out=tmp_path / "run")
    import torch

    checkpoint = torch.load(train(cfg), weights_only=True)
    assert checkpoint["config"]["labels"] == str(tmp_path / "labels")


def test_replace_edits_additions_in_place_and_originals_by_copy(tmp_path):
    store = LabelStore(tmp_path, DATA)
    n = len(DATA["pcd0011"].pos)
    store.add("pcd0011", GRASP)
    added = store.labels("pcd0011")[-1]
    store.replace("pcd0011", added, [321, 241, 41, 19, 31])
    assert len(store.labels("pcd0011")) == n + 1
    np.testing.assert_allclose(store.labels("pcd0011")[-1].grasp, [321, 241, 41, 19, 31])
    store.replace("pcd0011", store.labels("pcd0011")[0], [100, 100, 30, 15, 0])  # an original
    labels = store.labels("pcd0011")
    assert len(labels) == n + 1 and labels[-1].source == "added"
    assert json.loads((tmp_path / "pcd0011.json").read_text())["added"][-1]["edited_from"] == 0


def test_train_stops_at_a_tampered_store_file_with_its_name(tmp_path, capsys):
    from grasp_viz.cli import main

    labels = tmp_path / "labels"
    LabelStore(labels, DATA).add("pcd0002", GRASP)
    (labels / "pcd0002.json").write_text("null")
    code = main(["train", "--no-rerank", "--labels", str(labels), "--iterations", "1", "--no-pretrained", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and "pcd0002.json: corrupt corrections file" in err and "Traceback" not in err
