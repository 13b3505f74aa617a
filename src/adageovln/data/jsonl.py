"""JSON-lines files (one JSON object per line): the one reader of the project's record files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from adageovln.errors import DatasetError


def read_jsonl(path: str | Path, error: type[Exception] = DatasetError) -> list[tuple[int, dict[str, Any]]]:
    """(line number, record) of every non-empty line of `path`; [] when the file does not exist.

    A truncated last line (a process killed mid-write: no newline after it) is dropped; a broken
    line anywhere else, or a line that is not a JSON object, is one `error` naming the file and line.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8", errors="replace").split("\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if number == len(lines):  # no newline after it: the write was cut off
                continue
            raise error(f"{path}:{number}: not a JSON record ({exc}); the file is corrupt") from None
        if not isinstance(record, dict):
            raise error(f"{path}:{number}: a record is a JSON object, got {type(record).__name__}")
        records.append((number, record))
    return records
