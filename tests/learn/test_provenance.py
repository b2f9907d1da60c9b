"""learn.provenance: the code, card and libraries of every start of a run, read back even after a torn write."""

import subprocess

from learn.provenance import COMMIT_ENV, PROVENANCE, ROOT, append_start, git_state, read_starts, start_record


def test_the_commit_is_the_checkouts_head_and_without_git_the_one_its_copier_named(tmp_path, monkeypatch):
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    commit, dirty = git_state()
    assert commit == head.stdout.strip() and isinstance(dirty, bool)
    monkeypatch.setenv(COMMIT_ENV, "abc1234")
    assert git_state(tmp_path) == ("abc1234", None)  # a copy of the tree without .git: dirty unknown
    monkeypatch.delenv(COMMIT_ENV)
    assert git_state(tmp_path) == (None, None)


def test_starts_append_and_a_torn_last_line_is_skipped(tmp_path):
    a = start_record("cpu", ["apps.train_drone", "--seed", "1"])
    assert a["device"] == "cpu" and a["card"] and a["argv"] == ["apps.train_drone", "--seed", "1"]
    append_start(tmp_path, a)
    append_start(tmp_path, {**a, "argv": ["--resume"]})
    with open(tmp_path / PROVENANCE, "a") as f:
        f.write('{"started": "2026')  # a start killed mid-write
    assert [r["argv"] for r in read_starts(tmp_path)] == [a["argv"], ["--resume"]]
    assert read_starts(tmp_path / "nowhere") == []
