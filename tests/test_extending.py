"""docs/extending.md's Python examples run as written: a system and a lift of the user's own, from
the user's folder, trained and read back."""

import sys

from tests.test_readme import ROOT, python_blocks

EXTENDING = ROOT / "docs" / "extending.md"


def test_the_extending_page_has_examples():
    assert len(python_blocks(EXTENDING.read_text(encoding="utf-8"))) == 2


def test_the_extending_examples_run_in_an_empty_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the examples put the folder on the path
    namespace = {"__name__": "extending"}
    for index, source in enumerate(python_blocks(EXTENDING.read_text(encoding="utf-8"))):
        exec(compile(source, f"docs/extending.md python block {index}", "exec"), namespace)
    for module in ("mysystem", "mylift"):
        sys.modules.pop(module, None)
