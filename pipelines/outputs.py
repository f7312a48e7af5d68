"""What the benchmark command lines write: ``results.json`` and ``table.md`` in ``--out``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["write_results"]


def write_results(out: Path | None, result: Any, table: str) -> None:
    """Writes ``result`` as ``out/results.json`` and ``table`` as ``out/table.md`` (the
    folder made if missing); nothing when ``out`` is ``None``.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     write_results(Path(folder) / "bench", {"rows": []}, "| a |\\n")
        ...     sorted(p.name for p in (Path(folder) / "bench").iterdir())
        ['results.json', 'table.md']
    """
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=2))
    (out / "table.md").write_text(table)
