"""What the benchmark command lines write: ``results.json`` and ``table.md`` in ``--out``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["run_benchmark", "write_results"]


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


def run_benchmark(
    argv: Sequence[str] | None,
    parse_args: Callable[[Sequence[str] | None], argparse.Namespace],
    run: Callable[[argparse.Namespace], Any],
    table: Callable[[Any], str],
) -> tuple[argparse.Namespace, Any]:
    """A benchmark's command line: parses ``argv``, runs, prints the table and writes it with
    the results under ``--out`` (:func:`write_results`); returns the arguments and result."""
    args = parse_args(argv)
    result = run(args)
    text = table(result)
    print(text)
    write_results(args.out, result, text)
    return args, result
