"""The work folder (pipeline/stages/workdir.py): lock, manifest, filesystem errors.

Issue 10, items 3 and 4: two runs on one folder never mix their answers (an exclusive
lock, raced here by two real processes), ``--force`` deletes only what camnet wrote (its
manifest), and a filesystem error is one line naming the path, never a traceback.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.cli.main import main
from pipeline.config import SO2Config
from pipeline.errors import InputError
from pipeline.stages.workdir import (
    LOCK_NAME,
    MANIFEST_NAME,
    FolderLock,
    Manifest,
    WorkDir,
    atomic_write_bytes,
)
from tests.pipeline.frontend_data import calibrated_room

ROOT = Path(__file__).resolve().parents[2]


def _err_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


def _resumable_copy(tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the calibrated room's dataset and output folder (resumes from the store)."""
    dataset, run = calibrated_room()
    ds, out = tmp_path / "dataset", tmp_path / "out"
    shutil.copytree(dataset, ds)
    shutil.copytree(run.workdir.root, out)
    return ds, out


# --- the lock ------------------------------------------------------------------------


def test_a_second_lock_on_the_folder_is_refused_at_once_naming_the_holder(tmp_path):
    with FolderLock(tmp_path / "out"):
        info = json.loads((tmp_path / "out" / LOCK_NAME).read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        t0 = time.perf_counter()
        with pytest.raises(InputError) as exc:
            FolderLock(tmp_path / "out").acquire()  # another open file: flock conflicts
        assert time.perf_counter() - t0 < 1.0  # refused, not waited for
        msg = str(exc.value)
        assert msg.startswith(f"--out {tmp_path / 'out'} is in use by another camnet run (pid ")
        assert f"pid {os.getpid()} on {socket.gethostname()}: " in msg and "\n" not in msg
    with FolderLock(tmp_path / "out"):  # released: taken again
        pass


def test_a_held_lock_refuses_calibrate_through_the_cli(tmp_path, capsys):
    ds, out = _resumable_copy(tmp_path)
    with FolderLock(out):
        assert main(["calibrate", str(ds), "--out", str(out)]) == 4
        line = _err_line(capsys)
    assert f"camnet calibrate: error: --out {out} is in use by another camnet run (pid" in line


@pytest.mark.slow
def test_two_calibrate_processes_on_one_folder_never_mix_their_answers(tmp_path):
    """The race of the QA pass: the second run refuses at once and names the first."""
    dataset, _ = calibrated_room()
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline", "calibrate", str(dataset), "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # Two-view pairs in worker processes (their start takes a second or so): the first run
    # still holds the folder when the second one, started later, asks for it.
    slow = [
        "two_view.workers=2",
        "two_view.parallel_min_pairs=1",
        "two_view.parallel_min_seconds=0",
    ]
    first = subprocess.Popen(
        [*cmd, "--set", "report.plots=false", *(a for s in slow for a in ("--set", s))],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lock = out / LOCK_NAME
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # until the first run holds the lock
        try:
            if json.loads(lock.read_text())["pid"] == first.pid:
                break
        except (OSError, ValueError, KeyError):
            pass
        assert first.poll() is None, first.communicate()
        time.sleep(0.05)
    second = subprocess.run(
        [*cmd, "--set", "so2.method=tree"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    still_running = first.poll() is None
    out1, err1 = first.communicate(timeout=600)
    assert still_running, "the first run ended before the second started: no race tested"
    assert second.returncode == 4, second.stderr
    assert f"is in use by another camnet run (pid {first.pid} on {socket.gethostname()}: " in (
        second.stderr
    )
    assert "calibrate" in second.stderr.split("pid", 1)[1] and second.stdout == ""
    assert first.returncode == 0, err1
    result = json.loads((out / "result.json").read_text())
    # the first run's answer (the default method), not the second's (tree)
    assert result["method"] == SO2Config().method != "tree"
    printed = {ln.split()[0]: ln.split()[2] for ln in out1.splitlines()[1:7]}
    for cam in result["cameras"]:
        assert float(printed[cam["id"]]) == pytest.approx(cam["yaw_deg"], abs=6e-3)


# --- the manifest and --force ----------------------------------------------------------


def test_manifest_records_and_deletes_only_its_own_files(tmp_path):
    wd = WorkDir(tmp_path)
    wd.save_json("pairs", {"pairs": []})
    wd.save_plot("map", b"png")
    wd.save_stage_report("features", {"wall_s": 1.0})
    (tmp_path / "plots" / "my_holiday.png").write_bytes(b"holiday")
    (tmp_path / "reports" / "my_report.json").write_text("{}")
    recorded = json.loads((tmp_path / MANIFEST_NAME).read_text())["files"]
    assert recorded == ["pairs.json", "plots/map.png", "reports/features.json"]
    removed = wd.clear_outputs()
    assert sorted(removed) == recorded
    assert (tmp_path / "plots" / "my_holiday.png").read_bytes() == b"holiday"
    assert (tmp_path / "reports" / "my_report.json").read_text() == "{}"
    assert not (tmp_path / "pairs.json").exists() and not (tmp_path / "plots" / "map.png").exists()
    assert Manifest(tmp_path).files == set()
    outside = Manifest(tmp_path / "sub").record(tmp_path / "x.txt", "../y", tmp_path / "sub")
    assert outside.files == set()  # nothing outside the folder is ever recorded


def test_force_on_a_foreign_folder_keeps_the_users_files(tmp_path, capsys):
    """QA: --force deleted plots/my_holiday.png and reports/my_report.json."""
    ds, done = _resumable_copy(tmp_path)
    out = tmp_path / "mine"
    (out / "plots").mkdir(parents=True)
    (out / "reports").mkdir()
    (out / "plots" / "my_holiday.png").write_bytes(b"holiday")
    (out / "reports" / "my_report.json").write_text('{"mine": 1}')
    shutil.copy2(done / "camnet.sqlite", tmp_path / "store.sqlite")
    assert main(["calibrate", str(ds), "--out", str(out)]) == 4  # foreign: refused
    assert "not empty and not a camnet output folder" in _err_line(capsys)
    argv = ["calibrate", str(ds), "--out", str(out), "--force", "--set", "report.plots=false"]
    assert main(argv) == 0
    capsys.readouterr()
    assert (out / "plots" / "my_holiday.png").read_bytes() == b"holiday"
    assert (out / "reports" / "my_report.json").read_text() == '{"mine": 1}'
    files = Manifest(out).files
    assert "result.json" in files and "reports/features.json" in files
    assert "plots/my_holiday.png" not in files and "reports/my_report.json" not in files
    assert main(argv) == 0  # --force again: camnet's files go, the user's stay
    capsys.readouterr()
    assert (out / "plots" / "my_holiday.png").is_file() and (out / "result.json").is_file()
    assert (out / "reports" / "my_report.json").is_file()


def test_force_refuses_to_overwrite_a_users_file_at_an_output_name(tmp_path, capsys):
    ds, _ = _resumable_copy(tmp_path)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "report.md").write_text("my own report")
    assert main(["calibrate", str(ds), "--out", str(out), "--force"]) == 4
    assert "holds report.md, which camnet did not write; --force would overwrite" in (
        _err_line(capsys)
    )
    assert (out / "report.md").read_text() == "my own report"


def test_a_folder_of_an_older_camnet_is_still_cleared_by_force(tmp_path):
    _, out = _resumable_copy(tmp_path)
    (out / MANIFEST_NAME).unlink()  # as written before the manifest existed
    (out / "plots" / "my_holiday.png").write_bytes(b"holiday")
    wd = WorkDir(out)
    assert wd.is_camnet_folder()
    removed = wd.clear_outputs()
    assert "result.json" in removed and "camnet.sqlite" in removed
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == [
        LOCK_NAME,
        MANIFEST_NAME,
        "my_holiday.png",
    ]


# --- filesystem errors: one line naming the path ---------------------------------------


def test_out_under_a_file_is_one_line(tmp_path, capsys):
    ds, _ = _resumable_copy(tmp_path)
    (tmp_path / "afile").write_text("x")
    assert main(["calibrate", str(ds), "--out", str(tmp_path / "afile" / "out")]) == 4
    line = _err_line(capsys)
    assert f"--out {tmp_path / 'afile' / 'out'}: cannot create the folder (Not a directory)" in (
        line
    )
    assert main(["calibrate", str(ds), "--out", str(tmp_path / "afile")]) == 4
    assert "exists and is not a folder" in _err_line(capsys)


@pytest.mark.parametrize(
    "code, reason", [(errno.EROFS, "Read-only file system"), (errno.ENOSPC, "No space left")]
)
def test_read_only_mount_and_full_disk_are_one_line(tmp_path, capsys, monkeypatch, code, reason):
    """A read-only mount / full disk, simulated where every write of the folder passes."""
    with pytest.raises(InputError, match=rf"cannot write {tmp_path / 'a.json'}: {reason}"):
        monkeypatch.setattr(
            "pipeline.stages.workdir.os.fsync",
            lambda fd: (_ for _ in ()).throw(OSError(code, os.strerror(code))),
        )
        atomic_write_bytes(tmp_path / "a.json", b"{}")
    assert [p.name for p in tmp_path.iterdir()] == []  # no temporary file left behind
    ds, out = _resumable_copy(tmp_path)
    assert main(["calibrate", str(ds), "--out", str(out), "--set", "report.plots=false"]) == 4
    line = _err_line(capsys)
    assert line.startswith(f"camnet calibrate: error: cannot write {out}") and reason in line


def test_sqlite_full_disk_is_one_line(tmp_path, monkeypatch):
    from pipeline.frontend.store import Store

    with Store(tmp_path / "s.sqlite") as s:
        monkeypatch.setattr(s, "_conn", _FullDisk(s._conn))
        with pytest.raises(InputError, match=r"s\.sqlite: cannot write the store \(database or"):
            s.put_two_view("k", {"a": 1}, 0.1)
        monkeypatch.undo()


class _FullDisk:
    """A connection whose INSERTs fail as SQLite's do on a full disk."""

    def __init__(self, conn):
        self._conn = conn
        self.in_transaction = False

    def execute(self, sql, *args):
        if sql.startswith("INSERT"):
            self.in_transaction = True
            raise sqlite3.OperationalError("database or disk is full")
        return self._conn.execute(sql, *args)


def test_oserror_anywhere_is_one_line_at_the_cli(tmp_path, capsys, monkeypatch):
    """The CLI backstop: an OSError not mapped where it happened still names its path."""

    def boom(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "x"))

    monkeypatch.setattr("pipeline.stages.run.run_calibrate", boom)
    ds, out = _resumable_copy(tmp_path)
    assert main(["calibrate", str(ds), "--out", str(out)]) == 4
    assert _err_line(capsys) == f"camnet calibrate: error: {tmp_path / 'x'}: Permission denied"


def test_non_utf8_dataset_folder_is_refused_before_any_work(tmp_path, capsys):
    ds, _ = _resumable_copy(tmp_path)
    odd = Path(os.fsdecode(os.fsencode(str(tmp_path)) + b"/data\xff"))
    ds.rename(odd)
    out = tmp_path / "out2"
    assert main(["calibrate", str(odd), "--out", str(out)]) == 4
    line = _err_line(capsys)
    assert "DATASET_DIR b'" in line and "data\\xff': the path is not valid UTF-8" in line
    assert not out.exists()


def test_json_nested_100000_deep_is_one_line(tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    assert main(["estimate", str(deep), "--out", str(tmp_path / "r.json")]) == 3
    assert _err_line(capsys) == f"camnet estimate: error: {deep}: JSON nested too deeply to read"
    truth = tmp_path / "truth.json"
    truth.write_text('{"cameras": ' + "[" * 100_000 + "]" * 100_000 + "}")
    m = ROOT / "configs" / "examples" / "measurements_grid4.json"
    argv = ["estimate", str(m), "--out", str(tmp_path / "r.json"), "--ground-truth", str(truth)]
    assert main(argv) == 3
    assert "truth.json: JSON nested too deeply to read" in _err_line(capsys)


# --- images and store rows the user broke ----------------------------------------------


def test_image_symlink_loop_and_corrupt_store_row(tmp_path, capsys, caplog):
    ds, out = _resumable_copy(tmp_path)
    img = ds / "images" / "cam_05.png"
    img.unlink()
    img.symlink_to(ds / "images" / "loop.png")
    (ds / "images" / "loop.png").symlink_to(img)
    with sqlite3.connect(out / "camnet.sqlite") as db:  # one hand-corrupted row
        db.execute("UPDATE features SET keypoints = X'00ff' WHERE rowid = 1")
    argv = ["calibrate", str(ds), "--out", str(out), "--set", "report.plots=false"]
    assert main(argv) == 0
    capsys.readouterr()
    result = json.loads((out / "result.json").read_text())
    cam5 = next(c for c in result["cameras"] if c["id"] == "cam_05")
    assert cam5["status"] == "no_image" and "broken symlink or a symlink loop" in cam5["reason"]
    assert sum(c["status"] == "estimated" for c in result["cameras"]) == 5
    report = json.loads((out / "reports" / "features.json").read_text())
    assert report["computed"] == 1 and report["from_store"] == 4  # the corrupt row recomputed
    assert "is corrupt" in caplog.text


# --- the anchor actually used ---------------------------------------------------------


def test_an_anchor_without_image_is_replaced_and_the_result_says_so(tmp_path, capsys):
    """QA: the named anchor had no image, yet result.json still named it."""
    import yaml

    dataset, run = calibrated_room()
    ds, out = tmp_path / "dataset", tmp_path / "out"
    shutil.copytree(dataset, ds)
    shutil.copytree(run.workdir.root, out)
    doc = yaml.safe_load((ds / "cameras.yaml").read_text())
    doc["anchor"] = "cam_03"
    (ds / "cameras.yaml").write_text(yaml.safe_dump(doc))
    (ds / "images" / "cam_03.png").unlink()
    assert main(["calibrate", str(ds), "--out", str(out), "--set", "report.plots=false"]) == 0
    capsys.readouterr()
    result = json.loads((out / "result.json").read_text())
    cams = {c["id"]: c for c in result["cameras"]}
    assert cams["cam_03"]["status"] == "no_image"
    # the estimated cameras' component is anchored at the camera the result names
    estimated = next(c for c in result["components"] if c["num_edges"] > 0)
    assert result["anchor"] == "cam_00" == estimated["anchor"]
    assert cams["cam_00"]["yaw_rad"] == 0.0
    assert result["notes"][0].startswith("anchor 'cam_03' (named in ")
    assert result["notes"][0].endswith(
        "is no_image, so the yaws are relative to camera 'cam_00' instead"
    )


def test_calibrate_with_fl_at_its_cap_says_so_in_result_json(tmp_path, capsys):
    ds, out = _resumable_copy(tmp_path)
    argv = ["calibrate", str(ds), "--out", str(out), "--method", "fl"]
    argv += ["--set", "so2.fl_max_iterations=1", "--set", "report.plots=false"]
    assert main(argv) == 0
    capsys.readouterr()
    notes = json.loads((out / "result.json").read_text())["notes"]
    assert any(n.startswith("component 0: ") and "after 1 iterations" in n for n in notes)
