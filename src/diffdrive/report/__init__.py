"""Self-contained HTML reports of results folders (runs, studies, comparisons).

``write_report(folder)`` writes ``folder/report.html``: one file that embeds every figure and
table and fetches nothing, so it can be mailed, archived or opened offline.
"""

from diffdrive.report.writer import render_page, write_report

__all__ = ["render_page", "write_report"]
