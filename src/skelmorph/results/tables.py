"""Plain-text tables for the terminal (``skelmorph info``, cohort summaries)."""

from __future__ import annotations

from collections.abc import Sequence


def format_table(rows: Sequence[Sequence], header: Sequence[str]) -> str:
    """``rows`` under ``header`` as left-aligned columns, a dashed rule below the header."""
    cells = [list(header)] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
