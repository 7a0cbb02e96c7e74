"""The optional parts: ``pip install pfd`` brings what the daemon needs, and a command that needs an extra
that is missing says which, in one line, before it does any work."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

from pfd.cli import main
from pfd.diag.kinect import scan_usb
from pfd.extras import EXTRA_OF

ROOT = Path(__file__).resolve().parents[1]
PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"


def _missing(monkeypatch: pytest.MonkeyPatch, *modules: str) -> None:
    """Make ``import m`` fail for each module (and its submodules), as on an install without the extra."""
    for name in list(sys.modules):
        if name.partition(".")[0] in modules:
            monkeypatch.setitem(sys.modules, name, None)
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


def test_the_runtime_needs_none_of_the_extras_packages() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("=")[0].split(";")[0].strip().lower() for d in project["dependencies"]}
    assert names.isdisjoint({"matplotlib", "tqdm", "pyusb", "python-lzf", "pylibfreenect2"})
    extras = project["optional-dependencies"]
    for module, (extra, dist) in EXTRA_OF.items():
        assert any(d.lower().startswith(dist) for d in extras[extra]), (module, extra)


@pytest.mark.parametrize(
    ("argv", "module", "extra"),
    [
        (["trial", "--course", "short", "--trials", "1", "--no-progress"], "tqdm", "sim"),
        (["trial", "--course", "short", "--trials", "1", "--no-progress", "--plot-dir", "{tmp}/plots"], "matplotlib", "plot"),
        (["sim", "--course", "short", "--plot", "{tmp}/run.png"], "matplotlib", "plot"),
        (["detect", str(PERSON_PCD)], "lzf", "captures"),
    ],
)
def test_a_command_names_the_extra_it_needs(argv, module, extra, monkeypatch, tmp_path, capsys) -> None:
    _missing(monkeypatch, module)
    code = main([a.format(tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"pip install 'pfd[{extra}]'" in err, err
    assert list(tmp_path.iterdir()) == []  # refused before anything ran or was written


def test_map_show_needs_matplotlib_only_for_its_picture(monkeypatch, tmp_path, capsys) -> None:
    assert main(["map", "render", "--course", "short", "--out", str(tmp_path)]) == 0
    _missing(monkeypatch, "matplotlib")
    yaml_path = next(tmp_path.glob("*.yaml"))
    assert main(["map", "show", str(yaml_path), "--json"]) == 0
    capsys.readouterr()
    assert main(["map", "show", str(yaml_path), "--png", str(tmp_path / "map.png")]) == 2
    assert "--png needs matplotlib, which is not installed: pip install 'pfd[plot]'" in capsys.readouterr().err
    assert not (tmp_path / "map.png").exists()


def test_the_kinect_diagnostic_without_pyusb_says_why_the_bus_was_not_listed(monkeypatch) -> None:
    _missing(monkeypatch, "usb")
    devices, note = scan_usb()
    assert devices == []
    assert note == "listing the USB bus needs pyusb, which is not installed: pip install 'pfd[kinect]', so the USB bus was not listed"
