"""Load an HTML report in headless Chromium and say whether it really renders.

No Python dependency: the Chromium binary is run twice, once with ``--dump-dom`` on a copy of
the page into which a small harness script is injected (it records errors and, on load,
writes the image counts into an attribute of <html>), once with ``--screenshot``.

The copy is loaded from a fresh empty folder, so any reference to a file beside the report
breaks (a self-contained page does not notice), and DNS is mapped to nothing, so nothing can
leave the machine whatever the page asks for.

Use ``check_report_in_browser(path)`` from any test; ``find_chromium()`` is None when there is
no browser (skip with ``SKIP_REASON`` then).
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

SKIP_REASON = (
    "CHROMIUM NOT INSTALLED: run `apt-get install -y chromium` (Debian) or set "
    "DIFFDRIVE_CHROMIUM=/path/to/chrome; the report browser test DID NOT RUN"
)
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable",
              "chrome", "chrome-headless-shell", "headless_shell")
FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-extensions", "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio",
    "--no-default-browser-check", "--host-resolver-rules=MAP * ~NOTFOUND",
    "--enable-logging=stderr", "--v=0",
)
MARK = "data-diffdrive-check"

# Records every error the page can raise: uncaught exceptions, console.error, resources that
# fail to load (capture phase: those events do not bubble), CSP refusals; on load (and after
# any later error) publishes the results as JSON in <html data-diffdrive-check>.
HARNESS = """<script>(function () {
  var errs = [], loaded = false;
  function publish() {
    var imgs = Array.prototype.slice.call(document.images);
    var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
    var vis = imgs.filter(function (i) {
      var r = i.getBoundingClientRect();
      var css = i.checkVisibility ? i.checkVisibility({checkOpacity: true,
                                                       checkVisibilityCSS: true}) : true;
      return css && r.width > 0 && r.height > 0;
    });
    var ext = performance.getEntriesByType('resource').map(function (e) { return e.name; })
      .filter(function (n) { return n.indexOf('data:') !== 0; });
    // the first screen: what a reader sees before scrolling, the top SCREEN_W x SCREEN_H px
    // of the page as laid out at that width (the screenshot's window)
    var vw = SCREEN_W, vh = SCREEN_H;
    function onFirstScreen(el) {
      var r = el.getBoundingClientRect();
      return r.width > 0 && r.height > 0 && r.top < vh && r.bottom > 0 && r.left < vw &&
             r.right > 0;
    }
    var f = document.getElementById('findings');
    var fr = f ? f.getBoundingClientRect() : null;
    var first = {viewport: [window.innerWidth, vh], findings: !!(f && onFirstScreen(f)),
                 findings_top: fr ? fr.top : null, findings_bottom: fr ? fr.bottom : null,
                 findings_items: f ? f.querySelectorAll('li').length : 0,
                 figures: vis.filter(function (i) {
                   return i.complete && i.naturalWidth > 0 && onFirstScreen(i); }).length};
    // raw key=value labels in the text a reader sees, as laid out, and with every
    // collapsed block opened (a click away is still visible)
    var raw = /[A-Za-z_][A-Za-z0-9_.-]*=[^\\s=]+/g;
    var text = document.body ? document.body.innerText : '';
    var closed = text.match(raw) || [];
    var details = Array.prototype.slice.call(document.querySelectorAll('details'));
    var was = details.map(function (d) { return d.open; });
    details.forEach(function (d) { d.open = true; });
    var opened = (document.body ? document.body.innerText : '').match(raw) || [];
    details.forEach(function (d, i) { d.open = was[i]; });
    document.documentElement.setAttribute('MARK', JSON.stringify({
      images_total: imgs.length, images_loaded: ok.length, images_visible: vis.length,
      errors: errs, external_requests: ext, title: document.title,
      body_text_length: text.length, first_screen: first,
      raw_labels: closed.slice(0, 20), raw_labels_open: opened.slice(0, 20)}));
  }
  function rec(m) { errs.push(String(m).slice(0, 500)); if (loaded) publish(); }
  var oe = console.error;
  console.error = function () {
    rec('console.error: ' + Array.prototype.map.call(arguments, String).join(' '));
    return oe.apply(console, arguments);
  };
  window.addEventListener('error', function (ev) {
    var t = ev.target;
    if (t && t !== window && t.tagName) {
      rec('failed to load <' + t.tagName.toLowerCase() + '> ' +
          String(t.currentSrc || t.src || t.href || '').slice(0, 120));
    } else {
      rec('uncaught: ' + (ev.message || ev.error));
    }
  }, true);
  window.addEventListener('unhandledrejection', function (ev) {
    rec('unhandled rejection: ' + ev.reason);
  });
  document.addEventListener('securitypolicyviolation', function (ev) {
    rec('CSP refused ' + String(ev.blockedURI).slice(0, 120) + ' (' + ev.violatedDirective + ')');
  });
  window.addEventListener('load', function () { loaded = true; publish(); });
})();</script>""".replace("MARK", MARK)

# Chromium's own log lines for page messages; their level is not printed, so only messages
# that are errors by their wording count (console.error itself is caught by the harness).
_CONSOLE = re.compile(r':CONSOLE(?:\(\d+\)|:\d+)?\] "(.*)", source: (.*)$')
_ERROR_WORDS = ("Uncaught", "Refused to", "Failed to load", "Not allowed to load",
                "net::ERR", "violates the following Content Security Policy")


def find_chromium() -> str | None:
    """The browser binary: $DIFFDRIVE_CHROMIUM, else the first of CANDIDATES on PATH."""
    env = os.environ.get("DIFFDRIVE_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def inject_harness(page: str, screen: tuple[int, int] = (1200, 3000)) -> str:
    """The page with the harness as the first thing in <head>, before any other script;
    ``screen`` is the (width, height) of the first screen it reports on."""
    harness = HARNESS.replace("SCREEN_W", str(int(screen[0]))).replace("SCREEN_H",
                                                                         str(int(screen[1])))
    m = re.search(r"<head\b[^>]*>", page, flags=re.IGNORECASE)
    if m:
        return page[: m.end()] + harness + page[m.end():]
    return harness + page


def screenshot_is_nonblank(png: Path) -> bool:
    """More than a flat fill: several distinct grey levels and some spread."""
    import numpy as np
    from PIL import Image

    with Image.open(png) as im:
        grey = np.asarray(im.convert("L"), dtype=np.float64)
    return bool(np.ptp(grey) > 50 and np.unique(grey).size > 8 and grey.std() > 2.0)


def _run(binary: str, args: list[str], workdir: Path, timeout: float
         ) -> subprocess.CompletedProcess[str]:
    profile = workdir / "profile"
    profile.mkdir(exist_ok=True)
    cmd = [binary, *FLAGS, f"--user-data-dir={profile}", *args]
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL, check=False)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"chromium did not finish in {timeout:.0f} s: {' '.join(cmd)}") \
            from exc


def _console(stderr: str) -> tuple[list[str], list[str]]:
    """(all page console messages, those that are errors by their wording) from the log."""
    messages = []
    for line in stderr.splitlines():
        m = _CONSOLE.search(line)
        if m:
            messages.append(m.group(1))
    return messages, [m for m in messages if any(w in m for w in _ERROR_WORDS)]


def check_report_in_browser(html_path: Path | str, *, workdir: Path | None = None,
                            window: tuple[int, int] = (1200, 3000), budget_ms: int = 5000,
                            timeout: float = 120.0) -> dict[str, Any]:
    """Load ``html_path`` in headless Chromium; return what a reader would have seen.

    Keys: images_total, images_loaded (naturalWidth > 0), images_visible (laid out with a size
    and not hidden), console_errors (list of messages), console_messages (every console
    line), external_requests (non-data: resources the page fetched), screenshot_path,
    screenshot_nonblank, title, body_text_length; first_screen (in ``window``: whether the
    #findings block is on it, its top and bottom, its item count, the figures on it);
    raw_labels and raw_labels_open (``key=value`` strings in the visible text, as laid out
    and with every <details> opened). Raises RuntimeError if there is no browser
    or it gave no result; ``workdir`` (default a new temporary folder) keeps the copy, the
    profile and the screenshot.
    """
    binary = find_chromium()
    if binary is None:
        raise RuntimeError(SKIP_REASON)
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="report-"))
    work.mkdir(parents=True, exist_ok=True)
    page = work / "page" / "report.html"
    page.parent.mkdir(exist_ok=True)
    page.write_text(inject_harness(Path(html_path).read_text(encoding="utf-8"), window),
                    encoding="utf-8")
    url = page.resolve().as_uri()

    w, h = window
    dom = _run(binary, [f"--virtual-time-budget={budget_ms}", f"--window-size={w},{h}",
                        "--dump-dom", url], work, timeout)
    m = re.search(MARK + r'="([^"]*)"', dom.stdout)
    if m is None:
        tail = "\n".join(dom.stderr.splitlines()[-15:])
        raise RuntimeError(f"the harness gave no result (exit {dom.returncode}); "
                           f"chromium said:\n{tail}")
    found = json.loads(html.unescape(m.group(1)))
    messages, log_errors = _console(dom.stderr)

    shot = work / "screenshot.png"
    res = _run(binary, [f"--virtual-time-budget={budget_ms}", f"--screenshot={shot}",
                        f"--window-size={w},{h}", url], work, timeout)
    if not shot.exists():
        tail = "\n".join(res.stderr.splitlines()[-15:])
        raise RuntimeError(f"chromium wrote no screenshot (exit {res.returncode}):\n{tail}")

    errors = list(found["errors"]) + [e for e in log_errors
                                      if not any(e in h_err for h_err in found["errors"])]
    return {
        "images_total": int(found["images_total"]),
        "images_loaded": int(found["images_loaded"]),
        "images_visible": int(found["images_visible"]),
        "console_errors": errors,
        "console_messages": messages,
        "external_requests": list(found["external_requests"]),
        "screenshot_path": shot,
        "screenshot_nonblank": screenshot_is_nonblank(shot),
        "title": found["title"],
        "body_text_length": int(found["body_text_length"]),
        "first_screen": found["first_screen"],
        "raw_labels": list(found["raw_labels"]),
        "raw_labels_open": list(found["raw_labels_open"]),
    }
