"""The Foxglove layout of a flight: deploy/foxglove/liveris.json, built here with
foxglove-sdk's layout types so that it follows the SDK's format.

    python -m services.view.layout > deploy/foxglove/liveris.json

On the left the 3D scene in ``world`` (NWU): the frames, the RIS tiles and the
Tx -> RIS -> Rx path; on the right the plots, top to bottom: S21, the predicted
channel gain, the prediction error, the latency, the services' rates; below, the
services' warnings and errors. Topic names carry no leading slash, so each is quoted
in the message paths (Foxglove's syntax for such names).
"""

from __future__ import annotations

import json
from typing import Any

from schemas import keys
from services.view import core

# Services whose rates are plotted (view/status/<service>, from their status answers).
RATE_SERVICES = ("mav-ingest", "predictor", "optimizer", "ris-driver")


def path(topic: str, field: str, where: str = "") -> str:
    """A Foxglove message path: "topic"{filter}.field."""
    return f'"{topic}"{where}.{field}'


def series(
    topic: str, field: str, label: str, colour: str, where: str = ""
) -> tuple[str, str, str]:
    return path(topic, field, where), label, colour


# (title, [(message path, label, colour)]): what each plot shows.
PLOTS: tuple[tuple[str, list[tuple[str, str, str]]], ...] = (
    (
        "S21 (dB)",
        [
            series(keys.VNA_S21, "s21_db", "carrier", "#4e98e2"),
            series(keys.VNA_S21, "s21_band_avg_db", "band average", "#f5774d"),
        ],
    ),
    (
        "predicted gain h_eff (dB)",
        [series(keys.RIS_CONFIG, "h_eff_db", "h_eff_db", "#6bb06b")],
    ),
    (
        "prediction error (cm), against the truth",
        [
            series(
                core.TOPIC_PRED_ERROR,
                "position_error_cm",
                "forward propagation",
                "#4e98e2",
                '{method=="forward"}',
            ),
            series(
                core.TOPIC_PRED_ERROR,
                "position_error_cm",
                "last EKF estimate",
                "#f5774d",
                '{method=="last_ekf"}',
            ),
        ],
    ),
    (
        "latency (ms)",
        [
            series(core.TOPIC_LATENCY, "end_to_end_ms", "state -> board #OK", "#4e98e2"),
            series(core.TOPIC_LATENCY, "delay_ms", "state -> latch", "#6bb06b"),
            series(core.TOPIC_LATENCY, "board_rtt_ms", "board round trip", "#f5774d"),
        ],
    ),
    (
        "messages out (Hz)",
        [
            series(f"{core.STATUS_TOPIC_PREFIX}/{name}", "rate_out_hz", name, colour)
            for name, colour in zip(
                RATE_SERVICES, ("#4e98e2", "#f5774d", "#6bb06b", "#b07cc6"), strict=True
            )
        ],
    ),
)
SCENE_TOPICS = (core.TOPIC_TRANSFORMS, core.TOPIC_RIS, core.TOPIC_LINK)


def layout() -> Any:
    import foxglove.layouts as fl

    scene = fl.ThreeDeePanel(
        title="the RIS in world (NWU)",
        config=fl.ThreeDeeConfig(
            follow_tf=core.WORLD,
            fixed_frame=core.WORLD,
            topics={
                t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in SCENE_TOPICS[1:]
            },
            camera_state=fl.ThreeDeeCameraState(
                distance=5.0, perspective=True, phi=60.0, theta_offset=45.0, target=(0.0, 0.0, 1.0)
            ),
        ),
    )
    plots = [
        fl.SplitItem(
            content=fl.PlotPanel(
                title=title,
                config=fl.PlotConfig(
                    paths=[
                        fl.PlotSeries(value=value, label=label, color=colour, enabled=True)
                        for value, label, colour in lines
                    ],
                    show_legend=True,
                ),
            )
        )
        for title, lines in PLOTS
    ]
    logs = fl.LogPanel(
        title="warnings and errors of the services",
        config=fl.LogConfig(topic_to_render=core.TOPIC_LOG, min_log_level=3),
    )
    top = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(proportion=3, content=scene),
            fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=plots)),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[
                fl.SplitItem(proportion=4, content=top),
                fl.SplitItem(proportion=1, content=logs),
            ],
        )
    )


def layout_json() -> str:
    """The layout file's text: indented, keys in the SDK's order, a newline at the end."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
