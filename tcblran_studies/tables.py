"""Markdown tables and their numbers: one cell formatter, one table writer."""

from __future__ import annotations


def fmt(value, digits: int = 3, *, fixed: bool = False, none: str = "n/a") -> str:
    """A cell: None as `none`, a bool as yes/no, a float to `digits` significant digits (`fixed`:
    decimals), anything else (an int, text) as `str`."""
    if value is None:
        return none
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}{'f' if fixed else 'g'}}"
    return str(value)


def markdown_table(header, rows, **number) -> str:
    """A markdown table; every cell goes through `fmt(cell, **number)` (text stays as it is)."""
    line = lambda cells: "| " + " | ".join(fmt(c, **number) for c in cells) + " |"
    return "\n".join([line(header), "|" + "---|" * len(header), *map(line, rows)])


def mean_median(summary: dict) -> str:
    """`mean / median` of a summary with those keys."""
    return f"{fmt(summary['mean'])} / {fmt(summary['median'])}"
