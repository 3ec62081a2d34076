"""The layers of docs/layout.md, from the imports themselves: no module imports a layer
above its own, no modules import each other in a circle, no service imports another
service, and starting a service loads neither the analysis nor the lab nor the apps."""

from __future__ import annotations

import ast
import functools
import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import ROOT

# Bottom to top; a module may import its own layer and those below it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("liveris", "liveris.errors")),
    ("schemas", ("schemas",)),
    ("kernel", ("liveris.kernel",)),
    ("services", ("services",)),
    ("analysis", ("liveris.analysis",)),
    ("lab", ("liveris.lab",)),
    ("apps", ("liveris.apps", "liveris.__main__")),
)
PACKAGES = ("liveris", "schemas", "services")


def layer_of(module: str) -> int:
    best, rank = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            # the longest matching prefix decides: "liveris.kernel.x" is the kernel's
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    assert rank >= 0, f"{module}: in no layer of docs/layout.md"
    return rank


@functools.cache
def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports(module: str, path: Path) -> list[tuple[int, str]]:
    """(line, module imported) of every import, function-level ones included: a lazy
    import is still an arrow."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            known = modules()
            # "from liveris.analysis import report" imports a module, not a name
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((node.lineno, sub if sub in known else target))
    return [(n, m) for n, m in out if m.split(".")[0] in PACKAGES]


def test_every_module_is_in_a_layer() -> None:
    for module in modules():
        layer_of(module)


def test_no_module_imports_a_layer_above_its_own() -> None:
    upward = []
    for module, path in modules().items():
        mine = layer_of(module)
        for line, target in imports(module, path):
            if layer_of(target) > mine:
                theirs = LAYERS[layer_of(target)][0]
                upward.append(
                    f"{path.relative_to(ROOT)}:{line}: {module} ({LAYERS[mine][0]}) "
                    f"imports {target} ({theirs})"
                )
    assert not upward, "\n".join(upward)


def test_no_service_imports_another_service() -> None:
    sideways = []
    for module, path in modules().items():
        if not module.startswith("services."):
            continue
        own = module.split(".")[1]
        for line, target in imports(module, path):
            parts = target.split(".")
            if parts[0] == "services" and len(parts) > 1 and parts[1] != own:
                sideways.append(f"{path.relative_to(ROOT)}:{line}: imports {target}")
    assert not sideways, "\n".join(sideways)


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {module it imports: the line}, of this repository's modules."""
    known = modules()
    graph: dict[str, dict[str, int]] = {}
    for module, path in known.items():
        graph[module] = {}
        for line, target in imports(module, path):
            if target in known and target != module:
                graph[module].setdefault(target, line)
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str]:
    """One circle of imports (its modules, the first again at the end), or []."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(graph):
        if root in state:
            continue
        path = [root]
        todo = [iter(sorted(graph[root]))]
        state[root] = 1
        while todo:
            nxt = next(todo[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                todo.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                todo.append(iter(sorted(graph.get(nxt, {}))))
    return []


def test_no_modules_import_each_other_in_a_circle() -> None:
    """Function-level and TYPE_CHECKING imports included: a circle is one module that
    cannot be understood, tested or moved without the others (cli, up and bus_tools
    were one; declare, service and inbox another)."""
    graph = import_graph()
    circle = find_cycle(graph)
    arrows = [
        f"{modules()[a].relative_to(ROOT)}:{graph[a][b]}: {a} imports {b}"
        for a, b in itertools.pairwise(circle)
    ]
    assert not circle, "\n".join(arrows)


def test_the_check_sees_a_circle() -> None:
    graph = {"a": {"b": 1}, "b": {"c": 1, "d": 1}, "c": {"a": 1}, "d": {}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}, "c": {"b": 1}}) == []
    fake = {"liveris.kernel.declare": {"liveris.kernel.service": 40}}
    fake["liveris.kernel.service"] = {"liveris.kernel.declare": 20}
    assert find_cycle(fake) == [
        "liveris.kernel.declare",
        "liveris.kernel.service",
        "liveris.kernel.declare",
    ]


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """The walk itself: a kernel module importing the lab is found."""
    fake = tmp_path / "bad.py"
    fake.write_text("from liveris.lab.sim import services\n")
    found = imports("liveris.kernel.bad", fake)
    assert found and layer_of(found[0][1]) > layer_of("liveris.kernel.bad")


SERVICE_ENTRIES = (
    "services.mav_ingest",
    "services.predictor",
    "services.optimizer",
    "services.ris_driver",
    "services.recorder",
)
ABOVE_SERVICES = ("liveris.analysis", "liveris.lab", "liveris.apps")


@pytest.mark.parametrize("package", SERVICE_ENTRIES)
def test_starting_a_service_loads_no_analysis_lab_or_apps(package: str) -> None:
    """What `python -m services.<name> --help` has imported once its parser exists:
    the kernel and its own package, none of the layers above and no other service."""
    own = package
    code = (
        "import sys, runpy\n"
        f"sys.argv = ['{package}', '--help']\n"
        "try:\n"
        f"    runpy.run_module('{package}', run_name='__main__')\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('\\n'.join(sorted(sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    loaded = out.stdout.split("\n")
    wrong = [
        m
        for m in loaded
        if m.startswith(ABOVE_SERVICES)
        or (m.startswith("services.") and not (m == own or m.startswith(own + ".")))
    ]
    assert not wrong, f"{package} loaded {wrong}"
    assert any(m.startswith("liveris.kernel") for m in loaded)


# What `liveris <verb> --help` may load of the layers above the kernel: the command's
# own modules, and the verb's.
COMMAND = ("liveris.apps", "liveris.apps.cli", "liveris.apps.registry")
VERB_MODULES = {
    "predictor": ("services.predictor",),
    "router": ("services.router",),
    "status": ("liveris.apps.bus_tools",),
}


@pytest.mark.parametrize("verb", sorted(VERB_MODULES))
def test_a_verb_of_the_liveris_command_loads_its_own_modules_alone(verb: str) -> None:
    """The registry builds the parser of the verb being run alone: a service started
    as ``liveris <service>`` (as compose starts it) loads no other service, no analysis,
    no lab; ``liveris status`` (every health check) loads no service at all."""
    code = (
        "import sys\n"
        "from liveris.apps.cli import main\n"
        "try:\n"
        f"    main(['{verb}', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "sys.stdout = sys.__stdout__\n"
        "print('@@' + '\\n@@'.join(sorted(sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    loaded = [line[2:] for line in out.stdout.splitlines() if line.startswith("@@")]
    own = VERB_MODULES[verb]
    wrong = [
        m
        for m in loaded
        if (m.startswith(ABOVE_SERVICES) or m.startswith("services."))
        and m not in COMMAND
        and not any(m == o or m.startswith(o + ".") for o in own)
    ]
    assert not wrong, f"liveris {verb} loaded {wrong}"
