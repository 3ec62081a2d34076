"""deploy/foxglove/liveris.json: what services/view/layout.py builds, and every topic
and field it plots is one the view serves."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from liveris.kernel.options import BusOptions
from liveris.kernel.service import Service
from schemas import keys
from services.view import core, layout

ROOT = Path(__file__).resolve().parents[2]
LAYOUT = ROOT / "deploy" / "foxglove" / "liveris.json"
PATH_RE = re.compile(
    r'^"(?P<topic>[^"]+)"(?P<filter>\{(?P<field>\w+)=="(?P<value>[^"]*)"\})?\.(?P<leaf>\w+)$'
)


def panels(node: Any) -> list[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("type") == "panel":
            return [node]
        return [p for v in node.values() for p in panels(v)]
    if isinstance(node, list):
        return [p for v in node for p in panels(v)]
    return []


def test_the_layout_file_is_what_the_code_builds() -> None:
    assert LAYOUT.read_text() == layout.layout_json(), (
        "regenerate: python -m services.view.layout > deploy/foxglove/liveris.json"
    )


def test_every_plotted_path_is_a_field_the_view_serves() -> None:
    doc = json.loads(LAYOUT.read_text())
    found = panels(doc)
    kinds = [p["panelType"] for p in found]
    assert kinds.count("ThreeDee") == 1 and kinds.count("Log") == 1 and kinds.count("Plot") >= 4
    plotted = [s["value"] for p in found if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert plotted
    for value in plotted:
        m = PATH_RE.match(value)
        assert m, f'not a message path of the form "topic"{{f=="v"}}.field: {value}'
        topic = m["topic"]
        cls = keys.message_of(topic)
        if cls is not None:
            props = cls.json_schema()["properties"]
        elif topic.startswith(core.STATUS_TOPIC_PREFIX + "/"):
            # what the view makes of a service's status answer (last_in_age_s is null
            # before the first message: a number once there is one)
            props = core.status_entry(Service(topic.rsplit("/", 1)[1], BusOptions()).status(), 0)
            assert topic.rsplit("/", 1)[1] in layout.RATE_SERVICES
        else:
            props = core.schema_of(topic)[1]["properties"]
        assert m["leaf"] in props, value
        if m["filter"]:
            enum = props[m["field"]].get("enum")
            assert enum and m["value"] in enum, value
    three_d = next(p for p in found if p["panelType"] == "ThreeDee")
    assert three_d["config"]["followTf"] == core.WORLD
    assert set(three_d["config"]["topics"]) <= set(core.DRAWN)
    log_panel = next(p for p in found if p["panelType"] == "Log")
    assert log_panel["config"]["topicToRender"] == core.TOPIC_LOG
