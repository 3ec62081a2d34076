"""``liveris up`` with a restart policy of the test's (or the benchmark's): the real
command line, whose policy's timings are scaled down so that minutes of restarts take
seconds. The fields given replace the command line's (liveris.apps.up.RestartPolicy)."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

from liveris.apps.up import RestartPolicy

_LAUNCH = (
    "import json, sys; import liveris.apps.up as up; from liveris.apps.cli import main; "
    "fields = json.loads(sys.argv.pop(1)); base = up.RestartPolicy; "
    "up.RestartPolicy = lambda **kw: base(**{**kw, **fields}); "
    "sys.exit(main(sys.argv[1:]))"
)


def up_argv(compose: Path, logs: Path, policy: RestartPolicy | None = None) -> list[str]:
    """The argv of ``liveris up -f COMPOSE --logs LOGS``, under ``policy`` when given."""
    args = ["up", "-f", str(compose), "--logs", str(logs)]
    if policy is None:
        return [sys.executable, "-P", "-m", "liveris", *args]
    return [sys.executable, "-P", "-c", _LAUNCH, json.dumps(asdict(policy)), *args]
