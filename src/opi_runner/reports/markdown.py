"""Markdown tables as the reports write them (``table1.md``, ``fig5.md``)."""

from __future__ import annotations

from collections.abc import Sequence


def md_table(header: Sequence[str], lines: Sequence[str]) -> str:
    """A table of ``header`` over ``lines``, each line already a ``| a | b |`` row."""
    return "| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n" + "\n".join(lines) + "\n"


def md_section(caption: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A captioned table of ``rows`` (cells as text), as it follows a report's main table."""
    return f"\n{caption}\n\n" + md_table(header, ["| " + " | ".join(row) + " |" for row in rows])
