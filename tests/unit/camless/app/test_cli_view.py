"""``camless view DIR`` and ``camless run --view / --view-url``: what they open, and what they refuse before
anything starts (exit 2, the reason and the command to type named)."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from camless.app import cli
from camless.app.launch import run_info
from camless.app.scenario import load_scenario

REPO = Path(__file__).resolve().parents[4]


@pytest.fixture(autouse=True)
def _import_hooks_untouched():
    """``camless run`` called in a process leaves that process's imports alone (only a role process keeps pandas out)."""
    hooks = list(sys.meta_path)
    yield
    assert sys.meta_path == hooks


def _cli(capsys, *argv: str) -> tuple[int, str]:
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.fixture
def calls(monkeypatch) -> list[list[str]]:
    """The viewer commands ``camless view`` would run (no window is opened)."""
    got: list[list[str]] = []
    monkeypatch.setattr("subprocess.call", lambda argv: got.append(argv) or 0)
    return got


def test_view_of_a_run_folder_opens_its_run_rrd(tmp_path: Path, calls) -> None:
    (tmp_path / "run.rrd").write_bytes(b"")
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "engine.rrd").write_bytes(b"")  # parts beside run.rrd: the merged file is what opens
    assert cli.main(["view", str(tmp_path)]) == 0
    assert calls[0][1:3] == ["--bind", "127.0.0.1"] and calls[0][-1] == str(tmp_path / "run.rrd")


def test_view_of_a_folder_with_only_parts_says_how_to_merge_them(tmp_path: Path, capsys, calls) -> None:
    (tmp_path / "parts").mkdir()
    for name in ("engine", "scheduler"):
        (tmp_path / "parts" / f"{name}.rrd").write_bytes(b"")
    code, err = _cli(capsys, "view", str(tmp_path))
    assert code == 2 and f"camless merge {tmp_path}" in err and "2 parts" in err
    assert calls == []


@pytest.mark.parametrize("make", ["missing", "empty folder"])
def test_view_of_nothing_to_open_is_refused(tmp_path: Path, capsys, calls, make: str) -> None:
    target = tmp_path / "nothing"
    if make == "empty folder":
        target.mkdir()
    code, err = _cli(capsys, "view", str(target))
    assert code == 2 and str(target) in err
    assert ("no such file or folder" in err) if make == "missing" else ("no run.rrd and no parts" in err)
    assert calls == []


def test_run_takes_view_or_view_url_not_both(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        cli.main(["run", "single-cylinder", "--out", str(tmp_path / "o"), "--view", "--view-url", "rerun+http://127.0.0.1:9876/proxy"])
    assert stop.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def _closed_port() -> int:
    with socket.socket() as s:  # bound and closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(("url", "why"), [
    ("http://127.0.0.1:9876/", "not a viewer address"),
    ("rerun+http://127.0.0.1:9876/proxy; rm -rf /", "not a viewer address"),
    # the port is taken when the test runs, not at collection: the same test ids in every collecting process
    ("rerun+http://127.0.0.1:{closed_port}/proxy", "no viewer answers there"),
])
def test_run_refuses_a_viewer_address_it_cannot_stream_to_before_starting(tmp_path: Path, capsys, url: str, why: str) -> None:
    url = url.replace("{closed_port}", str(_closed_port()))
    out = tmp_path / "never"
    code, err = _cli(capsys, "run", "single-cylinder", "--out", str(out), "--view-url", url)
    assert code == 2 and "--view-url" in err and why in err
    assert not out.exists()  # nothing started, nothing written


def test_run_view_without_a_display_says_so_and_starts_nothing(tmp_path: Path, capsys, monkeypatch) -> None:
    # the real viewer binary, started with no display to open its window on: it exits at once
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    out = tmp_path / "run"
    code, err = _cli(capsys, "run", "single-cylinder", "--out", str(out), "--view")
    assert code == 2 and "--view: the viewer did not open" in err and f"camless view {out}" in err
    assert not (out / "run.json").exists() and not (out / "parts").exists()  # no run was started


def test_run_info_takes_a_viewer_address_and_nothing_else_there() -> None:
    sc = load_scenario(REPO / "scenarios" / "single-cylinder.toml")
    assert run_info(sc, "r-1", Path("/tmp/x")).viewer_url is None
    assert run_info(sc, "r-1", Path("/tmp/x"), "rerun+http://127.0.0.1:9876/proxy").viewer_url == "rerun+http://127.0.0.1:9876/proxy"
    for bad in ("http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1/proxy", "rerun+http://h:1/proxy/../x", "x" * 300):
        with pytest.raises(ValidationError, match="viewer_url"):
            run_info(sc, "r-1", Path("/tmp/x"), bad)
