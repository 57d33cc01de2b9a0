"""The Foxglove layout that opens a fleet's topics (:mod:`nhfleet.foxglove`).

Built with ``foxglove.layouts`` (the SDK's own layout model): on the left a 3D panel seen
from above in frame ``world`` with a grid, every robot's scene, the links and the formation
target; on the right tabs of plots (``z1..z5``, ``|nu|`` components, the two singular
margins, one series per robot) and the raw network statistics. Import it in Foxglove with
"Layouts -> Import from file".
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nhfleet.foxglove.scene import WORLD

__all__ = ["layout_for", "layout_path", "write_layout"]


def layout_path(mcap: str | Path) -> Path:
    """The layout file beside an MCAP file: ``run.mcap`` -> ``run.layout.json``."""
    p = Path(mcap)
    return p.with_name(p.stem + ".layout.json")


def _plot(title: str, series: list[tuple[str, str]]) -> Any:
    import foxglove.layouts as fl

    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=v, label=lab, timestamp_method="receiveTime")
               for v, lab in series]))


def layout_for(robots: Sequence[int], formation: bool = False, extent_m: float = 10.0
               ) -> Any:
    """The ``foxglove.layouts.Layout`` of a fleet of ``robots``."""
    import foxglove.layouts as fl

    topics: dict[str, Any] = {f"/robot/{r}/scene": fl.BaseRendererSceneUpdateTopicSettings(
        visible=True) for r in robots}
    topics["/graph/edges"] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    if formation:
        topics["/formation/target"] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    three = fl.ThreeDeePanel(title="fleet", config=fl.ThreeDeeConfig(
        follow_tf=WORLD, fixed_frame=WORLD, follow_mode="follow-none", topics=topics,
        layers={"grid": fl.BaseRendererGridLayerSettings(frame_id=WORLD, size=2 * extent_m,
                                                         divisions=2 * extent_m)},
        camera_state=fl.ThreeDeeCameraState(distance=2.5 * extent_m, perspective=False,
                                            phi=0.0, target=(0.0, 0.0, 0.0))))
    z_tabs = [fl.TabItem(title=f"z{c + 1}", content=_plot(
        f"z{c + 1}", [(f"/robot/{r}/state.z[{c}]", f"robot {r}") for r in robots]))
        for c in range(5)]
    nu = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=_plot(
        f"nu{c + 1} [rad/s]", [(f"/robot/{r}/state.nu[{c}]", f"robot {r}") for r in robots]))
        for c in range(3)])
    margins = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=_plot(name, [(f"/robot/{r}/state.margins[{k}]", f"robot {r}")
                                          for r in robots]))
        for k, name in enumerate(("|sin(beta2 - beta1)|", "|sin beta1 sin beta2|"))])
    net = fl.RawMessagesPanel(title="network statistics", config=fl.RawMessagesConfig(
        topic_path="/network/stats", expansion="all"))
    right = fl.TabContainer(tabs=[*z_tabs, fl.TabItem(title="nu", content=nu),
                                  fl.TabItem(title="margins", content=margins),
                                  fl.TabItem(title="network", content=net)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three), fl.SplitItem(proportion=2, content=right)]))


def write_layout(path: str | Path, robots: Sequence[int], formation: bool = False,
                 extent_m: float = 10.0) -> Path:
    """Write the layout JSON to ``path``; return it."""
    path = Path(path)
    text = layout_for(robots, formation, extent_m).to_json()
    path.write_text(json.dumps(json.loads(text), indent=2) + "\n")
    return path
