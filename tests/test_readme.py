"""The README is a short user's guide whose Python examples run as written."""

from __future__ import annotations

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MAX_README_BYTES = 12_000
FORBIDDEN = ("shared/", "SPEC")


def python_blocks(text: str) -> list[str]:
    """The bodies of every ```python fenced block, in order."""
    return re.findall(r"^```python[^\n]*\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def test_readme_has_python_examples():
    assert python_blocks(README.read_text(encoding="utf-8"))


@pytest.mark.slow  # CI's budget (examples/own_data.py, run by default, covers the same API); run before resolving
@pytest.mark.parametrize("index", range(len(python_blocks(README.read_text(encoding="utf-8")))))
def test_readme_python_block_runs(index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the examples write run folders relative to the working directory
    source = python_blocks(README.read_text(encoding="utf-8"))[index]
    code = compile(source, f"README.md python block {index}", "exec")
    exec(code, {"__name__": f"readme_block_{index}"})  # a fresh namespace; any exception fails


def test_readme_is_short():
    size = len(README.read_bytes())
    assert size < MAX_README_BYTES, f"README.md is {size} bytes; keep it under {MAX_README_BYTES}"


def test_docs_are_self_contained():
    files = [README, *sorted(p for p in DOCS.rglob("*") if p.is_file())]
    assert len(files) > 1, "docs/ holds no files"
    for path in files:
        text = path.read_text(encoding="utf-8")
        for word in FORBIDDEN:
            assert word not in text, f"{path.relative_to(ROOT)} mentions {word!r}"


def test_the_repository_stays_small_and_how_to_is_apart_from_findings():
    results = sum(p.stat().st_size for p in (ROOT / "results").rglob("*") if p.is_file())
    assert results < 5_000_000, f"results/ holds {results} bytes; keep per-step series out of it (under 5 MB)"
    how_to, findings = (DOCS / "control.md").read_text(), (DOCS / "control_study.md").read_text()
    assert len(how_to.encode()) < 20_000 and "(control_study.md)" in how_to  # the how-to points at the findings
    assert how_to.count("\n|") < 40 <= findings.count("\n|")  # the study's tables live in the findings page
