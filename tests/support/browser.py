"""Open a local HTML page in real headless Chromium and report what it shows.

Chromium is Debian's ``chromium`` (``/usr/bin/chromium``; ``CAMLESS_CHROMIUM`` names another
binary). Each call starts one browser on a ``file://`` URL, with no network: no proxy, every host
name resolving to nothing, no background or component updates, no remote debugging port, a fresh
profile in the caller's folder. It runs as its own process group, bounded by a timeout, and the
group is killed by the browser's PID on every path (Chromium leaves helper processes behind).

What is checked runs inside the browser: a copy of the page gets a probe script, allowed by its
hash in the page's own Content-Security-Policy (nothing else of the policy changes), that runs on
``load`` and writes into the DOM the page's rendered text (``innerText``), its sections' ids and text, every
``<img>`` as decoded (natural size, and how many coloured pixels it has, counted on a canvas) and
every CSP violation; ``--dump-dom`` returns that, and ``--screenshot`` (in the same run) takes the
window from the top of the page: make it tall enough for what should be seen (a URL with a
``#fragment`` gives a blank screenshot in this Chromium, so the window is not scrolled). A page whose
figures failed to decode shows ``natural_width == 0``; a figure that is blank shows no coloured pixels.

    from tests.support.browser import browser_available, inspect_page

    page = inspect_page(tmp_path / "report.html", work_dir=tmp_path / "browser")
    assert all(img.natural_width > 0 for img in page.images)
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tests.support.viewer import CHROMA_THRESHOLD, coloured_pixels

_PROBE_ATTR = "data-camless-probe"
_PROBE = """(() => {
  const violations = [];
  document.addEventListener('securitypolicyviolation', (e) => violations.push(e.violatedDirective + ' ' + e.blockedURI));
  window.addEventListener('load', () => {
    const images = [...document.images].map((img) => {
      let coloured = -1;
      if (img.complete && img.naturalWidth > 0) {
        const c = document.createElement('canvas');
        c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d');
        g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        coloured = 0;
        for (let i = 0; i < d.length; i += 4) {
          const hi = Math.max(d[i], d[i + 1], d[i + 2]), lo = Math.min(d[i], d[i + 1], d[i + 2]);
          if (d[i + 3] > 0 && hi - lo > %(threshold)d) coloured++;
        }
      }
      return {alt: img.alt, scheme: (img.currentSrc || img.src).split(':')[0], complete: img.complete,
              natural_width: img.naturalWidth, natural_height: img.naturalHeight, coloured_pixels: coloured,
              shown_width: img.getBoundingClientRect().width};
    });
    const out = {text: document.body.innerText, title: document.title, images: images, violations: violations,
                 sections: [...document.querySelectorAll('section[id]')].map((s) => [s.id, s.innerText]),
                 scripts: document.scripts.length};
    document.documentElement.setAttribute('%(attr)s', JSON.stringify(out));
  });
})();""" % {"threshold": CHROMA_THRESHOLD, "attr": _PROBE_ATTR}
_CSP_META = re.compile(r'<meta\s+http-equiv="Content-Security-Policy"\s+content="([^"]*)"\s*/?>', re.IGNORECASE)
_TERM_WAIT_S = 5.0


class BrowserError(RuntimeError):
    """Chromium could not be started, did not finish in time, or returned no probe."""


@dataclass(frozen=True)
class ImageShown:
    alt: str
    scheme: str  # "data" for an embedded figure
    complete: bool
    natural_width: int  # 0: not decoded (blocked, missing or broken)
    natural_height: int
    coloured_pixels: int  # pixels whose channel spread exceeds CHROMA_THRESHOLD; -1 when not decoded
    shown_width: float  # CSS px on the page


@dataclass(frozen=True)
class PageReport:
    text: str  # the rendered text (document.body.innerText)
    title: str
    sections: tuple[str, ...]  # ids of the page's <section>s, in order
    section_text: dict[str, str]  # each section's rendered text (table cells tab-separated, rows on lines)
    images: tuple[ImageShown, ...]
    csp_violations: tuple[str, ...]  # "directive blocked-uri", as the browser reported them
    scripts: int  # <script> elements, the probe's own included
    screenshot: Path | None
    screenshot_coloured_pixels: int | None
    seconds: float  # the browser's whole run, start to exit


def chromium_binary() -> Path | None:
    """The Chromium to use: ``CAMLESS_CHROMIUM``, else ``chromium`` on PATH, else None."""
    named = os.environ.get("CAMLESS_CHROMIUM")
    if named:
        return Path(named) if Path(named).is_file() else None
    found = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)
    return Path(found) if found else None


@functools.cache
def browser_available() -> str | None:
    """None if headless Chromium opens a small page here, else why not (cached per process)."""
    exe = chromium_binary()
    if exe is None:
        return "no Chromium here (Debian: apt-get install chromium; or set CAMLESS_CHROMIUM)"
    with tempfile.TemporaryDirectory(prefix="camless-browser-probe-") as tmp:
        page = Path(tmp) / "probe.html"
        page.write_text("<!DOCTYPE html><html><head><title>probe</title></head><body><p>ok</p></body></html>")
        try:
            got = inspect_page(page, work_dir=Path(tmp) / "work", timeout_s=60)
        except (BrowserError, OSError) as err:
            return f"headless Chromium ({exe}) does not run here: {err}"
    if "ok" not in got.text:
        return f"headless Chromium ({exe}) rendered no text"
    return None


def with_probe(page_html: str) -> str:
    """The page with the probe script first in its <head>, allowed by its hash in the page's own CSP."""
    digest = base64.b64encode(hashlib.sha256(_PROBE.encode()).digest()).decode()
    m = _CSP_META.search(page_html)
    if m is not None:
        policy = html.unescape(m.group(1))
        if re.search(r"(^|;)\s*script-src\b", policy):
            raise BrowserError("the page's policy has its own script-src; the probe would change it")
        policy += f"; script-src 'sha256-{digest}'"
        page_html = page_html[: m.start()] + f'<meta http-equiv="Content-Security-Policy" content="{html.escape(policy)}">' + page_html[m.end():]
        at = m.start() + len(page_html[m.start():].split(">", 1)[0]) + 1  # right after the policy: it must come first
    else:
        head = re.search(r"<head[^>]*>", page_html, re.IGNORECASE)
        at = head.end() if head else 0
    return page_html[:at] + f"<script>{_PROBE}</script>" + page_html[at:]


def inspect_page(page: Path, *, work_dir: Path, window_size: tuple[int, int] = (1280, 6000), screenshot: bool = True,
                 timeout_s: float = 90.0) -> PageReport:
    """Open ``page`` (a copy with the probe, written into ``work_dir``) in headless Chromium; see the module."""
    exe = chromium_binary()
    if exe is None:
        raise BrowserError("no Chromium here")
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    probed = work_dir / f"{Path(page).stem}.probe.html"
    probed.write_text(with_probe(Path(page).read_text(encoding="utf-8")), encoding="utf-8")
    shot = work_dir / f"{Path(page).stem}.png" if screenshot else None
    url = probed.resolve().as_uri()
    argv = [str(exe), "--headless", "--no-sandbox", "--disable-gpu", "--no-proxy-server", "--host-resolver-rules=MAP * ~NOTFOUND",
            f"--user-data-dir={work_dir / 'profile'}", "--no-first-run", "--no-default-browser-check", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--disable-extensions", "--disable-default-apps", "--hide-scrollbars",
            f"--window-size={window_size[0]},{window_size[1]}", "--dump-dom", *([f"--screenshot={shot}"] if shot else []), url]
    env = {**os.environ, "DBUS_SESSION_BUS_ADDRESS": "disabled:"}  # no session bus here: say so rather than let it search
    out_path, err_path = work_dir / "dom.html", work_dir / "chromium.log"
    t0 = time.monotonic()
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, start_new_session=True, env=env, cwd=work_dir)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise BrowserError(f"Chromium did not finish within {timeout_s:.0f} s (log: {err_path})") from None
        finally:
            _stop_group(proc)
    seconds = time.monotonic() - t0
    dom = out_path.read_text(encoding="utf-8", errors="replace")
    m = re.search(_PROBE_ATTR + r'="([^"]*)"', dom)
    if code != 0 or m is None:
        tail = err_path.read_text(errors="replace")[-1500:]
        raise BrowserError(f"Chromium exited with {code} and {'no' if m is None else 'a'} probe result; its log ends:\n{tail}")
    got = json.loads(html.unescape(m.group(1)))
    shot_px = None
    if shot is not None:
        if not shot.is_file():
            raise BrowserError(f"Chromium wrote no screenshot (log: {err_path})")
        shot_px = coloured_pixels(shot.read_bytes())
    return PageReport(
        text=got["text"], title=got["title"], sections=tuple(i for i, _ in got["sections"]), section_text=dict(got["sections"]),
        images=tuple(ImageShown(**{k: img[k] for k in ImageShown.__dataclass_fields__}) for img in got["images"]),
        csp_violations=tuple(got["violations"]), scripts=int(got["scripts"]), screenshot=shot,
        screenshot_coloured_pixels=shot_px, seconds=seconds,
    )


def _stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL, to the browser's process group (its id is the browser's PID): its helpers too."""
    for sig, wait_s in ((signal.SIGTERM, _TERM_WAIT_S), (signal.SIGKILL, _TERM_WAIT_S)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break  # the whole group is gone
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue
        if not _group_alive(proc.pid):
            break
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=_TERM_WAIT_S)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
