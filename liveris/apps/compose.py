"""compose.yaml as liveris reads it (``liveris up`` runs its services, ``liveris status
--expect-profile`` expects them): the services of some profiles, each as the liveris
arguments that run it on this host. Container paths are mapped back through the
file's volumes and devices, ``${VAR:-default}`` is expanded, and the eclipse/zenoh
router becomes ``liveris router`` with the same configuration file."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from liveris.errors import UsageError
from liveris.kernel.extras import require

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::([-?])([^}]*))?\}")
MAX_VALUE_CHARS = 4096  # no path, image name or argument of a service is longer


def expand(text: str, env: dict[str, str]) -> str:
    """compose's ${VAR}, ${VAR:-default} and ${VAR:?message} (an error when unset)."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        value = env.get(name)
        if value:
            return value
        if op == "?":
            raise UsageError(f"{name}: {arg or 'must be set'}")
        return arg if op == "-" else ""

    out = _VAR.sub(one, text)
    if "${" in out:
        raise UsageError(f"cannot expand {text!r}: an unterminated or unknown ${{...}}")
    return out


def load_compose(path: Path) -> dict[str, Any]:
    yaml = require("yaml")  # the `up` extra: without it, one line naming it

    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except RecursionError:
        raise UsageError(f"{path}: nested too deep to be a compose file") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict):
        raise UsageError(f"{path}: not a compose file (no services)")
    for name, svc in doc["services"].items():
        _check_service(path, name, svc)
    return doc


def _check_service(path: Path, name: object, svc: object) -> None:
    """The shapes this module reads, so that a wrong one is one line, not a traceback."""
    where = f"{path}: service {name!r}"
    if not isinstance(svc, dict):
        raise UsageError(f"{where}: expected a mapping, got {type(svc).__name__}")
    for key in ("command", "volumes", "devices", "profiles"):
        value = svc.get(key)
        if value is not None and not isinstance(value, list):
            raise UsageError(f"{where}: {key} must be a list, got {type(value).__name__}")

    def plain(key: str, value: object) -> None:
        # Checked before anything is turned into text: str() of a YAML alias bomb (a few
        # hundred bytes of anchors) never ends.
        if isinstance(value, dict | list) or len(str(value)) > MAX_VALUE_CHARS:
            raise UsageError(f"{where}: {key} must hold short plain values")

    for key in ("command", "profiles", "devices"):
        for item in svc.get(key) or []:
            plain(key, item)
    for item in svc.get("volumes") or []:
        for value in item.values() if isinstance(item, dict) else [item]:
            plain("volumes", value)
    if "image" in svc:
        plain("image", svc["image"])


def mounts(
    name: str, svc: dict[str, Any], base: Path, env: dict[str, str]
) -> list[tuple[str, str]]:
    """(container path, host path) for volumes and devices, longest container path first;
    a relative host path is relative to the compose file's folder, as in compose."""
    out = []
    for entry in [*svc.get("volumes", []), *svc.get("devices", [])]:
        if isinstance(entry, dict):  # the long syntax
            host = expand(str(entry.get("source", "")), env)
            container = expand(str(entry.get("target", "")), env)
        else:
            host, _, rest = expand(str(entry), env).partition(":")
            container = rest.split(":")[0]
        if not host or not container:
            raise UsageError(f"{name}: cannot read the mount {entry!r}")
        if not host.startswith(("/", ".", "~")):  # compose's rule, so no guessing here
            raise UsageError(
                f"{name}: {host!r} is a named volume to compose; give a path (/…, ./… or ~/…)"
            )
        host = os.path.expanduser(host)
        host_path = host if host.startswith("/") else str((base / host).resolve())
        out.append((container, host_path))
    return sorted(out, key=lambda m: -len(m[0]))


def local_argv(name: str, svc: dict[str, Any], base: Path, env: dict[str, str]) -> list[str]:
    """The liveris arguments that run this compose service here."""
    mapped = mounts(name, svc, base, env)

    def host(arg: str) -> str:
        for container, host_path in mapped:
            if arg == container or arg.startswith(container + "/"):
                return host_path + arg[len(container) :]
        return arg

    command = [expand(str(a), env) for a in svc.get("command", [])]
    if str(svc.get("image", "")).startswith("eclipse/zenoh"):
        args = ["router"]
        if "--config" in command:
            at = command.index("--config") + 1
            if at >= len(command):
                raise UsageError(f"{name}: --config without a file in {command}")
            args += ["--zenoh-config", host(command[at])]
        return args
    if len(command) < 2 or command[0] != "liveris":
        raise UsageError(f"{name}: command is not a liveris invocation: {command}")
    return [host(a) for a in command[1:]]


def selected(doc: dict[str, Any], *profiles: str) -> dict[str, dict[str, Any]]:
    """The services compose would start with these profiles (one without profiles
    always); ``all`` is every service."""
    return {
        n: s
        for n, s in doc["services"].items()
        if "all" in profiles or not s.get("profiles") or set(profiles) & set(s["profiles"])
    }
