"""The Foxglove layout shipped as ``config/foxglove-layout.json``, built with the SDK's ``foxglove.layouts``:
a 3D panel with the URDF (fetched from the viewer as an asset) driven by ``/joint_states``, plots of the
plot channel (reference against measured joint angles, motor torques commanded against measured, the
torque filter's activity, loop timing), the log panel on the daemon's events, and the diagnostics.

``python -m beltarmd.viewer.layout > config/foxglove-layout.json`` writes it anew.
"""
from __future__ import annotations

import json

import foxglove.layouts as fl

from .channels import DIAGNOSTICS_TOPIC, JOINT_STATES_TOPIC, LOG_TOPIC, STATE_TOPIC

URDF_URI = "package://beltarm/beltarm.urdf"
COLORS = ("#4e98e2", "#f5774d", "#61cbff", "#b26ff2")


def _plot(title: str, series: list[tuple[str, str, bool, int]], y_label: str) -> fl.PlotPanel:
    """``series``: (message path, label, dashed, colour index)."""
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=path, label=label, color=COLORS[colour % len(COLORS)],
                             line_style="dashed" if dashed else "solid", timestamp_method="receiveTime")
               for path, label, dashed, colour in series],
        show_legend=True, legend_display="floating", y_axis_label=y_label, following_view_width=10.0))


def _per_joint(field_a: str, label_a: str, field_b: str, label_b: str) -> list[tuple[str, str, bool, int]]:
    """``field_a`` dashed beside ``field_b``, one colour per joint (or motor)."""
    out = []
    for j in range(4):
        out.append((f"{STATE_TOPIC}.{field_a}[{j}]", f"{label_a} {j + 1}", True, j))
        out.append((f"{STATE_TOPIC}.{field_b}[{j}]", f"{label_b} {j + 1}", False, j))
    return out


def build_layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="arm", config=fl.ThreeDeeConfig(
        follow_tf="base", layers={
            "grid": fl.BaseRendererGridLayerSettings(instance_id="grid", layer_id="foxglove.Grid"),
            "beltarm-urdf": fl.BaseRendererUrdfLayerSettings(
                instance_id="beltarm-urdf", layer_id="foxglove.Urdf", label="beltarm", source_type="url",
                url=URDF_URI, control_mode="jointStates", joint_states_topic=JOINT_STATES_TOPIC)}))
    angles = _plot("joint angles: reference (dashed) / measured", _per_joint("reference", "ref", "measured", "θ"), "rad")
    torques = _plot("motor torques: commanded (dashed) / measured",
                    _per_joint("motor_torque_cmd", "cmd", "motor_torque", "ζ"), "Nm")
    timing = _plot("loop timing and torque filter", [(f"{STATE_TOPIC}.compute_us", "compute µs", False, 0),
                                                     (f"{STATE_TOPIC}.jitter_us", "jitter µs", False, 1),
                                                     (f"{STATE_TOPIC}.filter_active", "filter active", True, 2)], "µs")
    log = fl.LogPanel(title="daemon events", config=fl.LogConfig(topic_to_render=LOG_TOPIC, show_level=True,
                                                                 show_time=True, show_name=True))
    diagnostics = fl.RawMessagesPanel(title="diagnostics", config=fl.RawMessagesConfig(topic_path=f"{DIAGNOSTICS_TOPIC}.status"))
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=angles), fl.SplitItem(content=torques),
                                                         fl.SplitItem(content=timing)])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=three_d),
        fl.SplitItem(proportion=1, content=fl.TabContainer(tabs=[fl.TabItem(title="log", content=log),
                                                                 fl.TabItem(title="diagnostics", content=diagnostics)]))])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(content=left),
                                                                       fl.SplitItem(content=right)]))


def layout_json() -> str:
    return json.dumps(json.loads(build_layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
