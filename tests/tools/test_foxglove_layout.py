"""The shipped Foxglove layout is the generator's output, and every message path it plots names a
topic and a field of the published schemas (a renamed field would leave an empty plot)."""

from __future__ import annotations

import json
from pathlib import Path

from fluxtrack.runtime.publish import schemas
from fluxtrack.tools.foxglove_layout import N_DRIVES, dumps, layout

SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "foxglove" / "fluxtrack-layout.json"


def _field_exists(kind: str, path: list[str]) -> bool:
    node = schemas.BY_KIND[kind]
    for part in path:
        props = node.get("properties")
        if props is None or part not in props:
            return False
        node = props[part]
    return True


def _mosaic_ids(node) -> set[str]:
    if isinstance(node, str):
        return {node}
    return _mosaic_ids(node["first"]) | _mosaic_ids(node["second"])


def test_shipped_layout_is_the_generated_one():
    assert SHIPPED.read_text() == dumps(layout())


def test_every_plotted_path_is_a_schema_field_and_every_drive_has_its_panels():
    lay = json.loads(SHIPPED.read_text())
    cfg = lay["configById"]
    seen_topics = set()
    for panel_id, panel in cfg.items():
        for p in panel.get("paths", ()):
            topic, *field = p["value"].split(".")
            _, prefix, drive, kind = topic.split("/")
            assert prefix == "fluxtrack" and kind in schemas.KINDS, p["value"]
            assert _field_exists(kind, field), f"{panel_id}: {p['value']} is not a field of {schemas.name(kind)}"
            seen_topics.add((int(drive), kind))
    assert {(d, k) for d in range(N_DRIVES) for k in schemas.KINDS} == seen_topics
    tabs = cfg[lay["layout"]]["tabs"]
    assert [t["title"] for t in tabs] == ["fleet", *(f"drive {d}" for d in range(N_DRIVES))]
    for d, tab in enumerate(tabs[1:]):
        ids = _mosaic_ids(tab["layout"])
        assert all(i in cfg for i in ids)
        titles = " | ".join(cfg[i]["foxglovePanelTitle"] for i in ids)
        for what in ("speed", "angle", "flux", "tracked parameters", "health", "state"):
            assert f"drive {d}: {what}" in titles, (d, what)
    angle = cfg["Plot!d3angle"]["paths"]
    assert [p["value"] for p in angle] == ["/fluxtrack/3/estimate.theta_e", "/fluxtrack/3/estimate.theta_e_err"]
