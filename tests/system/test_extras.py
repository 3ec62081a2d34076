"""An install without the extras (pyproject.toml), as the Pi's image is: a verb that
needs one stops in one line naming it, exit 2, before any work; the Pi's services and
the recorder run without any (docs/deployment.md, "What each install holds")."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import zenoh

from liveris.apps.cli import main
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, free_port
from tests.support import ROOT
from tests.support.recordings import tiny_flight

EXTRAS = {"matplotlib": "analysis", "foxglove": "view", "yaml": "up"}


def without(monkeypatch: pytest.MonkeyPatch, *modules: str) -> None:
    """Imports of these fail in this process, as where their extra is not installed
    (None in sys.modules makes `import` raise ModuleNotFoundError)."""
    for name in list(sys.modules):
        if name.partition(".")[0] in modules:
            monkeypatch.delitem(sys.modules, name)
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2 and not out, (code, out, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


def test_eval_without_matplotlib_names_the_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    f = tiny_flight(tmp_path / "f.mcap", seconds=1)
    without(monkeypatch, "matplotlib", "foxglove")
    trim = ["--window", "trim", "--skip-start-s", "0.1", "--skip-end-s", "0.1"]
    err = one_line_error(capsys, ["eval", str(f), "--out", str(tmp_path / "r"), *trim])
    assert err == "liveris eval: error: needs matplotlib: pip install 'live-ris[analysis]'"
    assert not (tmp_path / "r").exists()  # said before anything was made
    # the tables need no figures: --json, and --out with --no-figures, run as before;
    # --foxglove draws with the view's own pure core, not foxglove-sdk
    fox = tmp_path / "fox.mcap"
    assert main(["eval", str(f), "--json", "--foxglove", str(fox), *trim]) == 0
    assert fox.is_file()
    assert main(["eval", str(f), "--out", str(tmp_path / "r"), "--no-figures", *trim]) == 0
    assert (tmp_path / "r" / "report.md").is_file()


def test_view_without_foxglove_names_the_extra(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    without(monkeypatch, "foxglove")
    # --nice 0: this process is not made nicer; the error comes before any session opens
    argv = ["view", "--nice", "0", "--connect", f"tcp/127.0.0.1:{free_port()}"]
    err = one_line_error(capsys, argv)
    assert err == "liveris view: error: needs foxglove-sdk: pip install 'live-ris[view]'"


@pytest.mark.parametrize(
    ("verb", "argv"),
    [
        ("up", ["up", "--dry-run", "--profile", "pi", "-f", str(ROOT / "compose.yaml")]),
        ("status", ["status", "--expect-profile", "pi", "-f", str(ROOT / "compose.yaml")]),
    ],
)
def test_compose_readers_without_pyyaml_name_the_extra(
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    verb: str,
    argv: list[str],
) -> None:
    without(monkeypatch, "yaml")
    err = one_line_error(capsys, argv)
    assert err == f"liveris {verb}: error: needs pyyaml: pip install 'live-ris[up]'"


def test_a_module_the_extra_imports_missing_is_named_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A broken install (one of the extra's own dependencies gone): the same remedy,
    with what is missing. A stand-in package, so that no half-imported matplotlib is
    left in this process."""
    from liveris.kernel import extras

    (tmp_path / "plotlib").mkdir()
    (tmp_path / "plotlib" / "__init__.py").write_text("import solver_gone\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(extras.EXTRAS, "plotlib", ("plot-lib", "analysis"))
    with pytest.raises(extras.MissingExtraError) as got:
        extras.require("plotlib")
    assert str(got.value) == "needs plot-lib (its solver_gone is missing): pip install " + (
        "'live-ris[analysis]'"
    )
    (tmp_path / "plotlib" / "__init__.py").write_text("")
    assert extras.require("plotlib").__name__ == "plotlib"
    monkeypatch.delitem(sys.modules, "plotlib")


def test_the_pis_services_run_without_the_extras(tmp_path: Path) -> None:
    """Each of the Pi's services and the recorder as its own process, with every
    extra's module made unimportable: each comes up on the bus and stops cleanly. The
    view, given the same, stops in one line (the block works in a child too)."""
    blocked = tmp_path / "blocked"
    for name in EXTRAS:
        (blocked / name).mkdir(parents=True)
        (blocked / name / "__init__.py").write_text(
            f"raise ModuleNotFoundError({f'No module named {name!r}'!r}, name={name!r})\n"
        )
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = BusOptions(connect=(endpoint,), namespace="extras", multicast_scouting=False)
    common = ("--connect", endpoint, "--namespace", "extras", "--no-multicast-scouting")
    router = zenoh.open(
        BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False).zenoh_config()
    )
    mp = pytest.MonkeyPatch()
    mp.setenv("PYTHONPATH", f"{blocked}:{ROOT}")  # ProcessGroup's children inherit it
    try:
        with ProcessGroup(tmp_path / "logs") as group:
            view = group.start("view", "view", "--port", str(free_port()), *common)
            group.start("recorder", "recorder", "--out", f"{tmp_path}/", *common)
            group.start("ris-driver", "ris-driver", "--device", str(tmp_path / "ris"), *common)
            group.start("optimizer", "optimizer", *common)
            group.start("predictor", "predictor", *common)
            group.start("mav-ingest", "mav-ingest", "--device", str(tmp_path / "fc"), *common)
            assert view.popen.wait(60) == 2
            log = view.log_path.read_text().strip()
            assert log == "liveris view: error: needs foxglove-sdk: pip install 'live-ris[view]'"
            group.procs.remove(view)
            with zenoh.open(bus.zenoh_config()) as session:
                assert group.wait_up(session, bus, timeout_s=60) is None, group.log_tails()
            codes = group.stop(timeout_s=10)
        assert codes == dict.fromkeys(codes, 0) and len(codes) == 5, group.log_tails()
    finally:
        mp.undo()
        router.close()


def test_the_extras_named_are_pyprojects_and_the_base_has_none_of_them() -> None:
    """What the one-line errors tell to install is what pyproject.toml's extras hold;
    `pip install live-ris` (and the Pi's image) installs none of them; `.[dev]`, the
    tests' install, all."""
    import re
    import tomllib

    from liveris.kernel.extras import EXTRAS as NAMED

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    name = lambda req: re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].lower()  # noqa: E731
    optional = project["optional-dependencies"]
    base = {name(r) for r in project["dependencies"]}
    for module, (dist, extra) in NAMED.items():
        assert dist in {name(r) for r in optional[extra]}, (module, extra)
        assert dist not in base, dist
    assert set(EXTRAS.values()) == {e for _, e in NAMED.values()}
    assert "live-ris[all]" in optional["dev"]
    assert optional["all"] == ["live-ris[analysis,view,up]"]
