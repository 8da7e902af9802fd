"""Look at a recording in the real rerun viewer, headless, and report what it shows.

The native viewer (the ``rerun`` binary shipped in the rerun_sdk wheel as ``rerun_cli/rerun``; the
``rerun`` on PATH is a Python wrapper around it) runs with ``--headless`` on 127.0.0.1 and a free
port, as its own process group, and is driven by ``rerun.experimental.ViewerClient``: open the
.rrd, wait until it has loaded, list the views of the active blueprint, and take a screenshot of
each. The viewer's UI is greyscale, so a view that draws a plot has coloured pixels and a view with
nothing to draw has none: ``coloured_pixels`` is the check.

Needs a Vulkan driver; without a GPU that is Mesa's lavapipe (Debian ``mesa-vulkan-drivers``).
:func:`viewer_available` says whether the viewer can run here. Every viewer started here is
stopped before the function that started it returns (SIGTERM to its process group, then SIGKILL).

    from tests.support.viewer import inspect_in_viewer, viewer_available

    report = inspect_in_viewer("run.rrd", screenshot_dir=tmp_path)
    assert report.view("cylinder 1").coloured_pixels > 0
"""

from __future__ import annotations

import functools
import importlib.util
import io
import os
import re
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

# A pixel is coloured when its channels differ by more than this (0-255). The viewer's chrome,
# grid lines and text are grey (channel spread <= ~10); plot lines use saturated palette colours.
CHROMA_THRESHOLD = 40

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_STAMP = re.compile(r"^\d{4}-\d\d-\d\dT[\d:.]+Z\s+")
_POLL_S = 0.1
_TERM_WAIT_S = 5.0
_KILL_WAIT_S = 5.0
# Without a Vulkan driver the viewer answers on its port and then panics creating its render context
# (measured: about 30 ms after it listens, later on a loaded machine), so an answer alone is not
# proof that it can draw.
_PROBE_SETTLE_S = 3.0
# The viewer shows a notification for each warning (the software rasterizer) and for some infos (a recording
# registered) over the top right of the viewport, for about 4 s (measured: on screen 3.2 s after the start, gone by
# 4.8 s); a view under them counts their coloured icons (466 pixels in the empty view of test_viewer_check once).
# No view is shot before this long after the viewer started and after it was asked to open the recording.
_TOAST_S = 5.0


class ViewerError(RuntimeError):
    """The headless viewer could not be started or did not do what it was asked."""


@dataclass(frozen=True)
class ViewShot:
    """One view of the active blueprint, as the viewer drew it."""

    name: str
    view_id: str
    view_class: str  # e.g. "TimeSeries"
    origin: str
    visible: bool
    screenshot: Path | None  # PNG of this view alone; None for a hidden view (not drawn) or one not asked for
    coloured_pixels: int  # pixels whose channel spread exceeds CHROMA_THRESHOLD
    settled: bool  # two consecutive screenshots of the window (its tab in front) gave the same count
    reports: tuple[str, ...]  # what the viewer says failed to visualize ("severity: summary")


@dataclass(frozen=True)
class ViewerReport:
    rrd_path: Path
    viewer_version: str | None
    recording: str | None  # store id of the active recording
    views: tuple[ViewShot, ...]  # in the order the viewer lists them (not the blueprint's layout order)
    window_screenshot: Path  # the whole viewer window
    window_coloured_pixels: int  # includes coloured UI chrome (warnings, selection): not a data check
    startup_s: float  # viewer process start until it answered
    load_s: float  # open() until the recording and its views had loaded
    total_s: float  # the whole call, stopping the viewer included
    log_path: Path  # the viewer's stdout and stderr

    @property
    def view_names(self) -> list[str]:
        return [v.name for v in self.views]

    def view(self, name: str) -> ViewShot:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(f"no view named {name!r}; the viewer shows {self.view_names}")


def rerun_binary() -> Path | None:
    """The native viewer binary inside the installed rerun_sdk wheel, or None."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        return None
    for d in spec.submodule_search_locations:
        exe = Path(d) / "rerun"
        if exe.is_file():
            return exe
    return None


def coloured_pixels(png: bytes) -> int:
    """How many pixels of a PNG are not grey (channel spread above CHROMA_THRESHOLD)."""
    import numpy as np
    from PIL import Image  # pillow comes with matplotlib, a camless dependency

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return int(((a.max(axis=-1) - a.min(axis=-1)) > CHROMA_THRESHOLD).sum())


@functools.cache
def viewer_available() -> str | None:
    """None if the headless native viewer starts and answers here, else why not.

    Starts the viewer once (about a second) and stops it; the answer is cached per process.
    """
    exe = rerun_binary()
    if exe is None:
        return "the rerun_sdk install has no rerun_cli/rerun binary"
    if not os.access(exe, os.X_OK):
        return f"{exe} is not executable"
    try:
        import PIL  # noqa: F401
        import rerun.experimental  # noqa: F401
    except ImportError as err:
        return f"cannot import what the check needs: {err}"
    with tempfile.TemporaryDirectory(prefix="camless-viewer-probe-") as tmp:
        proc = None
        try:
            proc, _client, port = _start_viewer(exe, Path(tmp), deadline=time.monotonic() + 30.0)
            time.sleep(_PROBE_SETTLE_S)
            if proc.poll() is not None:
                log_tail = _log_tail(Path(tmp) / f"viewer-{port}.log")
                raise ViewerError(f"viewer exited with code {proc.returncode}: {log_tail}")
        except ViewerError as err:
            return (
                f"the headless rerun viewer does not run here ({err}); on Debian: apt-get install mesa-vulkan-drivers"
            )
        finally:
            _stop(proc)
    return None


def inspect_in_viewer(
    rrd_path: str | os.PathLike, *, timeout_s: float = 60, screenshot_dir: str | os.PathLike | None = None,
    only: Iterable[str] | None = None,
) -> ViewerReport:
    """Open ``rrd_path`` in a fresh headless viewer and report its views and what each one draws.

    Screenshots (one PNG per view, plus ``window.png``) and the viewer's log go to
    ``screenshot_dir`` (created if needed; a new temporary directory, left in place, if None).
    ``timeout_s`` bounds the start-up and the load (TimeoutError / ViewerError past it) and the
    screenshots (no new round after it: views then say ``settled=False``); each viewer call can
    overrun the deadline by at most its own 15 s limit. The viewer is stopped before this returns or
    raises. Raises ViewerError if the viewer cannot start, or TimeoutError if it does not load.
    ``only`` names the views to shoot (the others are listed, not shot: ``screenshot`` None); default all.
    """
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    rrd = Path(rrd_path).resolve()  # the viewer resolves paths against its own working directory
    if not rrd.is_file():
        raise FileNotFoundError(rrd)
    exe = rerun_binary()
    if exe is None:
        raise ViewerError("the rerun_sdk install has no rerun_cli/rerun binary")
    out = Path(screenshot_dir) if screenshot_dir is not None else Path(tempfile.mkdtemp(prefix="camless-viewer-"))
    out.mkdir(parents=True, exist_ok=True)

    proc = None
    try:
        proc, client, port = _start_viewer(exe, out, deadline=deadline)
        t_up = time.monotonic()

        t_open = time.monotonic()
        opened = client.open([str(rrd)])
        state = _wait_loaded(client, set(opened.store_ids), deadline)
        t_loaded = time.monotonic()
        time.sleep(max(0.0, min(t_open + _TOAST_S, deadline) - time.monotonic()))  # the notifications gone (bounded)

        # The viewer fetches a recording's chunks when a view first needs them: the first frames
        # after the load can draw empty plots. Shoot the whole window until two shots agree, then
        # each view once. A view in a tab that is not shown is not drawn at all: each tab is brought
        # to the front in turn (its container's active tab set in the blueprint) and shot the same way.
        wanted = None if only is None else set(only)
        visible = [v for v in state.views if v.visible and (wanted is None or v.name in wanted)]
        counts: dict[str, int] = {}
        settled_ids: set[str] = set()
        paths = {v.view_id: out / f"view-{i:02d}-{_slug(v.name)}.png" for i, v in enumerate(state.views)}
        rounds = _tab_rounds(client, visible)
        for tab, (show, ids) in enumerate(rounds):
            if not ids:
                continue  # nothing asked for in this tab
            show()
            client.take_screenshot()  # paints the tab once: what it needs is fetched from here on
            window_counts: list[int] = []
            for _shot in range(6):
                png = client.take_screenshot()
                window_counts.append(coloured_pixels(png))
                if len(window_counts) >= 2 and window_counts[-1] == window_counts[-2]:
                    settled_ids |= ids
                    break
                if time.monotonic() > deadline:
                    break
            if len(rounds) > 1:  # the whole window with this tab in front, for a person to look at
                (out / f"window-tab-{tab}.png").write_bytes(png)
            for v in visible:
                if v.view_id in ids:
                    shot = client.take_screenshot(v.view_id)
                    paths[v.view_id].write_bytes(shot)
                    counts[v.view_id] = coloured_pixels(shot)
        window_png = client.take_screenshot()
        window = out / "window.png"
        window.write_bytes(window_png)

        shots = tuple(
            ViewShot(
                name=v.name,
                view_id=v.view_id,
                view_class=v.view_class,
                origin=v.origin,
                visible=v.visible,
                screenshot=paths[v.view_id] if v.view_id in counts else None,
                coloured_pixels=counts.get(v.view_id, 0),
                settled=v.view_id in settled_ids,
                reports=tuple(f"{r.severity}: {r.summary}" for r in v.reports),
            )
            for v in state.views
        )
        version, recording = state.viewer_version, state.active_recording
    finally:
        _stop(proc)
    return ViewerReport(
        rrd_path=rrd,
        viewer_version=version,
        recording=recording,
        views=shots,
        window_screenshot=window,
        window_coloured_pixels=coloured_pixels(window_png),
        startup_s=t_up - t0,
        load_s=t_loaded - t_up,
        total_s=time.monotonic() - t0,
        log_path=out / f"viewer-{port}.log",
    )


# --- the viewer process -------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log_tail(path: Path, lines: int = 8) -> str:
    try:
        text = _ANSI.sub("", path.read_text(errors="replace"))
    except OSError:
        return ""
    # drop the backtrace frames and timestamps; prefer the panic and error messages
    keep = [_STAMP.sub("", ln.strip()) for ln in text.splitlines() if ln.strip() and not re.match(r"\s*(\d+:|at )", ln)]
    bad = [ln for ln in keep if "panicked" in ln or "ERROR" in ln]
    return " | ".join(bad[-3:] or keep[-lines:])


def _start_viewer(exe: Path, workdir: Path, *, deadline: float):
    """Start the headless viewer on 127.0.0.1:<free port>; return (process, client, port) once it answers.

    If the port was taken in the meantime, rerun does not fail: it assumes the listener is another
    viewer and forwards to it. So the viewer's own log must say it listens on our port, else retry.
    On any failure the process started here is stopped before raising.
    """
    from rerun.experimental import ViewerClient

    last = "no attempt"
    for _attempt in range(3):
        port = _free_port()
        log_path = workdir / f"viewer-{port}.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [str(exe), "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen"],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=workdir,
                start_new_session=True,  # its own session and process group: stopped as a group
            )
        ok = False
        try:
            listening = f"Listening for gRPC connections on 127.0.0.1:{port}"
            while True:
                if time.monotonic() > deadline:
                    raise ViewerError(f"no answer from the viewer in time: {_log_tail(log_path)}")
                code = proc.poll()
                if code is not None:
                    raise ViewerError(f"viewer exited with code {code}: {_log_tail(log_path)}")
                text = log_path.read_text(errors="replace")
                if "already listening at this address" in text:
                    last = f"port {port} was taken"
                    break  # retry on another port
                if listening in text:
                    client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                    try:
                        client.get_state()
                    except Exception:  # noqa: BLE001 - not ready yet (or gone: poll() tells next round)
                        time.sleep(_POLL_S)
                        continue
                    if proc.poll() is None:
                        ok = True
                        return proc, client, port
                time.sleep(_POLL_S)
        finally:
            if not ok:
                _stop(proc)
    raise ViewerError(f"could not start the viewer on a free port ({last})")


def _stop(proc: subprocess.Popen | None) -> None:
    """Stop the viewer's process group: SIGTERM, a bounded wait, then SIGKILL to whatever is left."""
    if proc is None:
        return
    pgid = proc.pid  # start_new_session: the viewer leads its own group
    try:
        os.killpg(pgid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=_TERM_WAIT_S)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(pgid, signal.SIGKILL)  # the leader if it ignored SIGTERM, and any child it left
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=_KILL_WAIT_S)
    except subprocess.TimeoutExpired as err:
        raise ViewerError(f"viewer pid {proc.pid} survived SIGKILL for {_KILL_WAIT_S} s") from err


def _wait_loaded(client, store_ids: set[str], deadline: float):
    """Poll until nothing is loading, the opened recording is active with its timelines, and the
    list of views is the same twice in a row (the file's blueprint replaces the default one)."""
    prev = None
    state = None
    while time.monotonic() < deadline:
        state = client.get_state()
        active = next((r for r in state.recordings if r.store_id == state.active_recording), None)
        ready = (
            not state.loading
            and active is not None
            and (not store_ids or state.active_recording in store_ids)
            and bool(active.timelines)
        )
        key = tuple((v.view_id, v.name) for v in state.views) if ready else None
        if ready and key == prev:
            return state
        prev = key
        time.sleep(_POLL_S)
    raise TimeoutError(f"the viewer did not finish loading in time; last state: {state}")


def _tab_rounds(client, views) -> list[tuple]:
    """[(bring a tab to the front, ids of the views it shows)]: one round per tab of the blueprint's
    tab containers (views outside every tab are shot in the first round); one round if it has none."""
    import copy

    ids = {v.view_id.replace("-", "") for v in views}
    everything = {v.view_id for v in views}
    try:
        current = client.get_blueprint()
    except Exception:  # noqa: BLE001 - no blueprint to read: the views as they are
        return [(lambda: None, everything)]
    bp = current.blueprint
    containers = {k.rsplit("/", 1)[-1].replace("-", ""): v.get("ContainerBlueprint", {}) for k, v in bp.items() if k.startswith("/container/")}

    def views_under(ref: str) -> set[str]:
        kind, _, uid = ref.partition("/")
        uid = uid.replace("-", "")
        if kind == "view":
            return {uid} & ids
        out: set[str] = set()
        for child in containers.get(uid, {}).get("contents", []):
            out |= views_under(child)
        return out

    rounds = []
    for key, entry in bp.items():
        c = entry.get("ContainerBlueprint", {})
        if c.get("container_kind") != "Tabs":
            continue
        for tab in c.get("contents", []):
            def show(key=key, tab=tab):
                doc = copy.deepcopy(bp)
                doc[key]["ContainerBlueprint"]["active_tab"] = tab
                client.set_blueprint(doc, store_id=current.store_id)
            rounds.append((show, views_under(tab)))
    in_tabs = set().union(*(r[1] for r in rounds)) if rounds else set()
    by_id = {v.view_id.replace("-", ""): v.view_id for v in views}
    rounds = [(show, {by_id[i] for i in got}) for show, got in rounds]
    rest = {by_id[i] for i in ids - in_tabs}
    if not rounds:
        return [(lambda: None, everything)]
    rounds[0] = (rounds[0][0], rounds[0][1] | rest)
    return rounds


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "view"
