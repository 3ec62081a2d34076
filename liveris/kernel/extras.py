"""The optional parts of an install (pyproject.toml's extras): what no service on the Pi
runs is left out of its image and of ``pip install live-ris`` (docs/deployment.md, "What
each install holds"). A verb that needs one loads it through ``require``, and without it
stops in one line naming the extra to install, exit code 2, before it does any work."""

from __future__ import annotations

import importlib
from types import ModuleType

from liveris.errors import UsageError

# module -> (its distribution, the extra that installs it)
EXTRAS: dict[str, tuple[str, str]] = {
    "matplotlib": ("matplotlib", "analysis"),
    "foxglove": ("foxglove-sdk", "view"),
    "yaml": ("pyyaml", "up"),
}


class MissingExtraError(UsageError):
    """An optional dependency a verb needs is not installed."""


def require(module: str) -> ModuleType:
    """``module`` (a key of EXTRAS, or a submodule of one), imported; MissingExtraError when
    it, or a module it imports, cannot be."""
    root = module.partition(".")[0]
    dist, extra = EXTRAS[root]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        # A module it imports missing is a broken install of it: the same remedy.
        other = exc.name and exc.name.partition(".")[0] != root
        why = f" (its {exc.name} is missing)" if other else ""
        raise MissingExtraError(f"needs {dist}{why}: pip install 'live-ris[{extra}]'") from None
