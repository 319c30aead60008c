"""A banner at the end of the run when the browser test was skipped: a skip is easy to miss."""

from __future__ import annotations

from typing import Any

from tests.report.browser import SKIP_REASON


def pytest_terminal_summary(terminalreporter: Any) -> None:
    skipped = [r for r in terminalreporter.stats.get("skipped", [])
               if SKIP_REASON in str(getattr(r, "longrepr", ""))]
    if skipped:
        terminalreporter.write_sep("!", f"{len(skipped)} report browser test(s) SKIPPED",
                                   red=True, bold=True)
        terminalreporter.write_line(SKIP_REASON, red=True, bold=True)
