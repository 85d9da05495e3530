"""The real-data files in tests/data are the ones tests/data/README.md lists, byte for byte."""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"
ROW = re.compile(r"^\| `([^`]+)` \| (\d+) \| `([0-9a-f]{64})` \|")


def listed() -> dict[str, tuple[int, str]]:
    rows = (ROW.match(line) for line in (DATA / "README.md").read_text().splitlines())
    return {m[1]: (int(m[2]), m[3]) for m in rows if m}


def test_every_real_data_file_matches_the_readme():
    table = listed()
    present = {str(p.relative_to(DATA / "realdata")) for p in (DATA / "realdata").rglob("*") if p.is_file()}
    assert len(table) == 41 and set(table) == present
    for name, (size, sha256) in table.items():
        data = (DATA / "realdata" / name).read_bytes()
        assert (len(data), hashlib.sha256(data).hexdigest()) == (size, sha256), name
