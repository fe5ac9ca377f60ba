"""A griffe extension (mkdocs.yml, mkdocstrings' ``extensions``): the package's docstrings are
reST-flavoured (``:class:`~a.B` `` roles, doctest blocks anywhere); before mkdocstrings
renders one as Markdown, its roles become code spans and its doctests fenced ``pycon`` blocks
(``hooks.markdown_of_docstring``, the same rewrite as the env pages')."""

from __future__ import annotations

import sys
from pathlib import Path

import griffe

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hooks import markdown_of_docstring


class MarkdownDocstrings(griffe.Extension):
    def on_object(self, *, obj, loader, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown_of_docstring(obj.docstring.value)
