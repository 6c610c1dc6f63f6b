"""The one rule of the run logs: a line counts once its newline is written; a torn tail is cut before
appending, so later records stay readable; a damaged committed line is an error, never a silent stop."""

import json

import pytest

from common.jsonl import JsonlAppender, JsonlError, cut_torn_tail, read_jsonl


def test_torn_last_line_is_left_out(tmp_path):
    path = tmp_path / "eval.jsonl"
    path.write_text('{"version": 1}\n{"version": 2}\n{"vers')
    assert read_jsonl(path) == [{"version": 1}, {"version": 2}]
    assert read_jsonl(tmp_path / "missing.jsonl") == []


def test_appending_after_a_torn_line_keeps_every_record_readable(tmp_path):
    path = tmp_path / "eval.jsonl"
    path.write_text('{"version": 1}\n{"vers')
    log = JsonlAppender(path)
    assert log.cut_bytes == len('{"vers')
    for version in (2, 3):
        log.append({"version": version})
    assert [record["version"] for record in read_jsonl(path)] == [1, 2, 3]
    assert path.read_text().endswith("\n") and cut_torn_tail(path) == 0


def test_a_damaged_committed_line_is_an_error_naming_it(tmp_path):
    path = tmp_path / "train.jsonl"
    path.write_text("\n".join([json.dumps({"step": 100}), "not json", json.dumps({"step": 300})]) + "\n")
    with pytest.raises(JsonlError, match="train.jsonl: line 2 is not a JSON record"):
        read_jsonl(path)
