"""JSON-lines run logs (train.jsonl, eval.jsonl, controller.jsonl): one record per line, appended."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Records of a JSON-lines log, oldest first; a torn last line (a run killed mid-write) is left out."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records
