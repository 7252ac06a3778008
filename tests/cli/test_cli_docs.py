"""docs/cli.md matches every command's --help: a documented flag cannot change silently."""

from __future__ import annotations

from moirs.clidoc import DOC, render


def test_cli_doc_is_current() -> None:
    assert DOC.read_text() == render(), (
        "a command's flags changed: run `python -m moirs.clidoc` and review the diff of docs/cli.md"
    )
