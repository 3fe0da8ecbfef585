"""The Foxglove layout of the live view: camera frame, mirror OPD, residual per mode, forces, SR, parameters.

``config/foxglove_layout.json`` is :func:`layout` written by ``python -m soul_ao.live_layout
[--namespace /soul] > config/foxglove_layout.json`` (a test checks the file is what this module
writes, and that the topics it names are those the live view serves). The file has the form that the
Foxglove app exports and imports (*Layouts*, *Import from file*): ``configById`` (panel id ->
configuration), ``layout`` (the split tree). The panel configurations are made with foxglove-sdk's
layout classes (``foxglove.layouts``), whose field names are those of Foxglove's own panels.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from soul_ao.live_messages import FORCES_TOPIC, HISTOGRAM_SUFFIX, IMAGE_SUFFIX

#: Panel ids (Foxglove's ``<PanelType>!<id>``) in the order of :func:`panels`.
PANEL_IDS = ("Image!soul_wfs_frame", "Image!soul_mirror_opd", "Plot!soul_residual_modes",
             "Plot!soul_force_histogram", "Plot!soul_strehl", "Parameters!soul_parameters")


def panels(namespace: str = "/soul") -> dict[str, Any]:
    """Panel id -> foxglove.layouts panel, for topics under ``namespace``."""
    import foxglove.layouts as fl

    ns = namespace.rstrip("/")
    forces = f"{ns}/{FORCES_TOPIC}{HISTOGRAM_SUFFIX}"
    made = [
        fl.ImagePanel(title="WFS camera frame (pyramid model)",
                      config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=f"{ns}/wfs_frame{IMAGE_SUFFIX}"))),
        fl.ImagePanel(title="ASM mirror OPD",
                      config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=f"{ns}/mirror_opd{IMAGE_SUFFIX}"))),
        fl.PlotPanel(title="Residual per KL mode [nm]", config=fl.PlotConfig(
            x_axis_val="index", x_axis_label="mode", y_axis_label="residual [nm]",
            paths=[fl.PlotSeries(value=f"{ns}/residual_modes.data[:]", label="residual", enabled=True)])),
        fl.PlotPanel(title="ASM forces: actuators per force bin", config=fl.PlotConfig(
            x_axis_val="currentCustom", x_axis_label="force [N]", y_axis_label="actuators",
            x_axis_path=fl.PlotXAxisPath(value=f"{forces}.force_n[:]", enabled=True),
            paths=[fl.PlotSeries(value=f"{forces}.actuators[:]", label="actuators", enabled=True,
                                 line_interpolation="step")])),
        fl.PlotPanel(title="Strehl ratio over time", config=fl.PlotConfig(
            x_axis_val="timestamp", y_axis_label="SR", min_y_value=0.0, max_y_value=1.0,
            paths=[fl.PlotSeries(value=f"{ns}/strehl.data[0]", label="SR", enabled=True,
                                 timestamp_method="receiveTime")])),
        fl.ParametersPanel(title="Loop parameters"),
    ]
    return dict(zip(PANEL_IDS, made))


def layout(namespace: str = "/soul") -> dict[str, Any]:
    """The layout as the Foxglove app exports it: three columns (images, modal plots, SR and parameters)."""
    config_by_id = {}
    for panel_id, panel in panels(namespace).items():
        data = json.loads(panel.to_json())
        config = dict(data.get("config") or {})
        if data.get("title"):
            config["foxglovePanelTitle"] = data["title"]
        config_by_id[panel_id] = config
    wfs, opd, residual, forces, strehl, params = PANEL_IDS

    def column(top: str, bottom: str) -> dict[str, Any]:
        return {"first": top, "second": bottom, "direction": "column", "splitPercentage": 50}

    tree = {"first": column(wfs, opd), "second": {"first": column(residual, forces),
                                                   "second": column(strehl, params),
                                                   "direction": "row", "splitPercentage": 50},
            "direction": "row", "splitPercentage": 33}
    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


def layout_topics(data: dict[str, Any]) -> set[str]:
    """The topics a layout's panels read (image topics, the topic part of plot paths)."""
    topics = set()
    for config in data["configById"].values():
        image = (config.get("imageMode") or {}).get("imageTopic")
        if image:
            topics.add(image)
        paths = [p.get("value") for p in config.get("paths") or []] + [(config.get("xAxisPath") or {}).get("value")]
        topics.update(p.split(".", 1)[0] for p in paths if p)
    return topics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="print the live view's Foxglove layout (JSON)")
    parser.add_argument("--namespace", default="/soul", help="the graph's namespace (default /soul)")
    args = parser.parse_args(argv)
    sys.stdout.write(json.dumps(layout(args.namespace), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
