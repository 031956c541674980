"""The run-directory protocol (tvsjax.rundir): modes new / resume / force, staged assembly,
and the command line's translation of its errors into flags."""

from __future__ import annotations

import argparse
import json

import pytest

from tvsjax.cli.args import run_dir_message
from tvsjax.rundir import (
    MANIFEST,
    NotARunDir,
    NothingToResume,
    RunDir,
    RunDirExists,
    RunDirMismatch,
    RunDirNotWritable,
    read_manifest,
)


def test_open_new_resume_and_mismatch(tmp_path):
    out = tmp_path / "run"
    rd = RunDir.open(out, kind="sweep", job_hash="abc", mode="new", extra=1)
    m = json.loads((out / MANIFEST).read_text())
    assert m["kind"] == "sweep" and m["job_hash"] == "abc" and m["extra"] == 1
    assert m["finished"] is None and m["provenance"]["tvsjax_version"]
    rd.write_json("part.json", {"x": 1})
    with pytest.raises(RunDirExists) as exc:
        RunDir.open(out, kind="sweep", job_hash="abc", mode="new")
    assert exc.value.resumable and exc.value.kind == "sweep"
    with pytest.raises(RunDirExists) as exc:
        RunDir.open(out, kind="sweep", job_hash="other", mode="new")
    assert not exc.value.resumable
    again = RunDir.open(out, kind="sweep", job_hash="abc", mode="resume")
    assert again.resumed and (out / "part.json").exists()
    with pytest.raises(RunDirMismatch, match="different sweep job"):
        RunDir.open(out, kind="sweep", job_hash="other", mode="resume")
    with pytest.raises(RunDirMismatch, match="holds a sweep run, not a tune run"):
        RunDir.open(out, kind="tune", job_hash="abc", mode="resume")
    again.finish(steps=3)
    assert read_manifest(out)["finished"] and read_manifest(out)["steps"] == 3


def test_resume_needs_a_run_and_force_replaces(tmp_path):
    with pytest.raises(NothingToResume, match="does not exist"):
        RunDir.open(tmp_path / "none", kind="sweep", job_hash="a", mode="resume")
    assert not (tmp_path / "none").exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("mine")
    with pytest.raises(NothingToResume, match="no tvsjax run manifest"):
        RunDir.open(plain, kind="sweep", job_hash="a", mode="resume")
    with pytest.raises(RunDirExists) as exc:
        RunDir.open(plain, kind="sweep", job_hash="a", mode="new")
    assert exc.value.kind is None and not exc.value.resumable
    RunDir.open(plain, kind="sweep", job_hash="a", mode="force")
    assert sorted(p.name for p in plain.iterdir()) == [MANIFEST]
    f = tmp_path / "file"
    f.write_text("x")
    for mode in ("new", "force"):
        with pytest.raises(NotARunDir, match="not a directory"):
            RunDir.open(f, kind="sweep", job_hash="a", mode=mode)
    empty = tmp_path / "empty"
    empty.mkdir()
    RunDir.open(empty, kind="sweep", job_hash="a")  # an empty directory is new


def test_staged_commit_discard_and_force(tmp_path):
    out = tmp_path / "sim"
    with RunDir.staged(out, kind="simulate", job_hash="h") as rd:
        assert rd.path != out and rd.path.parent == tmp_path and not out.exists()
        rd.write_text("a.txt", "A")
    assert (out / "a.txt").read_text() == "A" and read_manifest(out)["finished"]
    with pytest.raises(RunDirExists):
        RunDir.staged(out, kind="simulate", job_hash="h")
    with pytest.raises(RuntimeError), RunDir.staged(out, kind="simulate", job_hash="h",
                                                    force=True) as rd:  # fmt: skip
        rd.write_text("b.txt", "B")
        raise RuntimeError("failed half way")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", MANIFEST]  # old run untouched
    assert [p.name for p in tmp_path.iterdir()] == ["sim"]  # no temporary left behind
    with RunDir.staged(out, kind="simulate", job_hash="h2", force=True) as rd:
        rd.write_text("c.txt", "C")
    assert sorted(p.name for p in out.iterdir()) == ["c.txt", MANIFEST]
    assert read_manifest(out)["job_hash"] == "h2"


def test_unwritable_place_fails_before_any_work(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a directory should be")
    with pytest.raises(RunDirNotWritable, match="cannot create its parent"):
        RunDir.staged(blocker / "sub" / "run", kind="simulate", job_hash="h")
    with pytest.raises(RunDirNotWritable):
        RunDir.open(blocker / "run", kind="sweep", job_hash="h")


def test_cli_messages_name_the_flags(tmp_path):
    exists = RunDirExists(tmp_path, f"{tmp_path}: directory is not empty", resumable=True,
                          kind="sweep")  # fmt: skip
    both = argparse.Namespace(resume=False, force=False)
    msg = run_dir_message(exists, both)
    assert msg.startswith(f"--out {tmp_path}") and "--resume" in msg and "--force" in msg
    only_force = argparse.Namespace(force=False)
    assert "--resume" not in run_dir_message(exists, only_force)
    missing = NothingToResume(tmp_path, f"{tmp_path}: nothing to resume")
    assert "without --resume" in run_dir_message(missing, both)
