"""The atomic write the package's small-file writers share."""

from __future__ import annotations

import pytest

from gradcem_torchrl.files import write_atomic


def test_an_atomic_write_replaces_the_file_whole_and_a_failed_one_leaves_nothing(tmp_path):
    target = tmp_path / "curves" / "eval.csv"
    write_atomic(target, "step,return\n")
    write_atomic(target, "step,return\n1,2.0\n")  # replaces, never appends
    assert target.read_text() == "step,return\n1,2.0\n"
    write_atomic(target, "ünïcode\n")
    assert target.read_bytes() == "ünïcode\n".encode()
    blocked = tmp_path / "a folder"
    (blocked / "inside").mkdir(parents=True)
    with pytest.raises(OSError):
        write_atomic(blocked, b"data")  # the rename onto a non-empty folder fails
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a folder", "curves"]
    assert [p.name for p in target.parent.iterdir()] == ["eval.csv"]
