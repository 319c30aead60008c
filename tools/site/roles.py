"""A griffe extension of the documentation site: the docstrings' Sphinx roles as links.

The docstrings cross-reference with reStructuredText roles (``:func:`diffdrive.api.load```,
``:class:`~diffdrive.sim.engine.Result```). mkdocstrings renders docstrings as Markdown, where a
role would show as its raw text; this extension rewrites each to an optional autoref: a link
when the target is on a page of the site, the name in code otherwise (never a warning).
"""

from __future__ import annotations

import html
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:mod|func|class|meth|attr|data|obj|exc|const):`(?P<ref>[^`]+)`")


def _autoref(m: re.Match[str], scope: str) -> str:
    ref = re.sub(r"\s+", " ", m.group("ref")).strip()
    title, _, target = ref.partition("<")
    if target:  # :func:`title <target>`
        target, shown = target.rstrip(">").strip(), title.strip()
    else:
        short = ref.startswith("~")
        target = ref.lstrip("~").lstrip(".").replace(" ", "")
        shown = target.rsplit(".", 1)[-1] if short else target
    if "." not in target and scope:
        target = f"{scope}.{target}"  # a name of the docstring's own module
    target = target.rstrip("()")
    return (f'<autoref identifier="{html.escape(target)}" optional>'
            f"<code>{html.escape(shown)}</code></autoref>")


class SphinxRoles(griffe.Extension):
    """Sphinx roles in docstrings become optional autorefs."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        doc = obj.docstring
        if doc is None or ":" not in doc.value:
            return
        module = obj.module.path if not obj.is_module else obj.path
        doc.value = ROLE.sub(lambda m: _autoref(m, module), doc.value)
