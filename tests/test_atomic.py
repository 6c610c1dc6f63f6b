"""Whole-file writes: the usual permissions, nothing left behind on failure, leftovers swept."""

import errno
import os
import stat

import pytest

from common.atomic import WriteError, sweep_temp_files, write_atomically
from common.checkpoint import load_checkpoint, save_checkpoint
from common.cli import run_cli
from common.jsonl import JsonlAppender


def test_written_file_has_the_permissions_the_umask_gives(tmp_path):
    previous = os.umask(0o022)
    try:
        write_atomically(tmp_path / "config.json", "{}")
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "config.json").stat().st_mode) == 0o644
    assert (tmp_path / "config.json").read_text() == "{}"


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "state.json"
    write_atomically(target, "old")

    def crash(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(WriteError, match=f"cannot write {target}: No space left on device"):
        write_atomically(target, "new")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_a_missing_folder_or_a_full_log_is_a_one_line_error_naming_the_file(tmp_path, monkeypatch, capsys):
    missing = tmp_path / "gone" / "summary.json"
    with pytest.raises(WriteError, match=f"cannot write {missing}: No such file or directory"):
        write_atomically(missing, "{}")
    log = JsonlAppender(tmp_path / "eval.jsonl")

    def full(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    assert run_cli(lambda _argv: log.append({"version": 1}), []) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith(f"error: cannot write {log.path}: No space left on device")
    assert len(error.splitlines()) == 1


def test_leftovers_of_killed_writes_are_swept(tmp_path):
    (tmp_path / ".latest.pt.1a2b3c4d.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / "latest.pt").write_bytes(b"kept")
    assert [p.name for p in sweep_temp_files(tmp_path)] == [".latest.pt.1a2b3c4d.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt"]


def test_checkpoints_go_through_the_same_write(tmp_path):
    import torch

    payload = {"format": 1, "model": {"state_encoder.mean": torch.zeros(2)}, "state_dim": 2}
    save_checkpoint(payload, tmp_path / "a.pt")
    assert load_checkpoint(tmp_path / "a.pt")["state_dim"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]
