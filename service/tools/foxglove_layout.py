"""The Foxglove layout shipped as deploy/foxglove/fluxtrack-layout.json, generated here.

    python -m fluxtrack.tools.foxglove_layout > deploy/foxglove/fluxtrack-layout.json

A tab "fleet" (speed and state of every drive), then one tab per drive id 0..15 with plots of
speed, angle (and its error where the source has truth: `fluxtrack replay --out x.mcap` of a
sim log), flux, the tracked parameters, health (NIS, state transitions). Every message path uses
the topics and fields of `fluxtrack.runtime.publish.schemas` (tests/tools/test_foxglove_layout.py
checks it and that the shipped file is this output). Import it in Foxglove: Layouts -> Import.
"""

from __future__ import annotations

import json
from typing import Any, Iterable

from fluxtrack.runtime.publish.schemas import topic

N_DRIVES = 16


def _plot(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {"foxglovePanelTitle": title,
            "paths": [{"value": p, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
                      for p, label in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}


def _states(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {"foxglovePanelTitle": title, "paths": [{"value": p, "label": label, "timestampMethod": "receiveTime"}
                                                   for p, label in paths], "isSynced": True}


def _stack(ids: list[str], direction: str = "column") -> Any:
    """A mosaic splitting the panels evenly."""
    if len(ids) == 1:
        return ids[0]
    return {"first": ids[0], "second": _stack(ids[1:], direction), "direction": direction,
            "splitPercentage": 100.0 / len(ids)}


def drive_panels(d: int, prefix: str = "fluxtrack") -> dict[str, dict[str, Any]]:
    est, par, st = (topic(prefix, d, k) for k in ("estimate", "params", "status"))
    return {
        f"Plot!d{d}speed": _plot(f"drive {d}: speed (rad/s)", [(f"{est}.w_M", "w_M"), (f"{est}.w_M_err", "w_M error")]),
        f"Plot!d{d}angle": _plot(f"drive {d}: angle (rad)", [(f"{est}.theta_e", "theta_e"),
                                                            (f"{est}.theta_e_err", "theta_e error (where truth exists)")]),
        f"Plot!d{d}flux": _plot(f"drive {d}: flux (rotor, Wb)", [(f"{est}.psi_r", "psi_r"), (f"{est}.psi_r_alpha", "alpha"),
                                                               (f"{est}.psi_r_beta", "beta")]),
        f"Plot!d{d}params": _plot(f"drive {d}: tracked parameters", [(f"{par}.R_s", "R_s (ohm)"), (f"{par}.L_s", "L_s (H)"),
                                                                     (f"{par}.J", "J (kg m^2)"), (f"{par}.tau_L", "tau_L (N m)")]),
        f"Plot!d{d}nis": _plot(f"drive {d}: health (NIS)", [(f"{est}.nis", "NIS"), (f"{st}.extra.health.nis_mean", "window mean"),
                                                           (f"{est}.lambda", "lambda")]),
        f"StateTransitions!d{d}state": _states(f"drive {d}: state", [(f"{est}.state", "estimate"), (f"{st}.state", "status"),
                                                                     (f"{st}.extra.health.health", "health")]),
    }


def layout(drives: Iterable[int] = range(N_DRIVES), prefix: str = "fluxtrack") -> dict[str, Any]:
    drives = list(drives)
    config: dict[str, dict[str, Any]] = {
        "Plot!fleetspeed": _plot("fleet: speed (rad/s)", [(f"{topic(prefix, d, 'estimate')}.w_M", f"drive {d}") for d in drives]),
        "StateTransitions!fleetstate": _states("fleet: state", [(f"{topic(prefix, d, 'status')}.state", f"drive {d}")
                                                                for d in drives]),
    }
    tabs = [{"title": "fleet", "layout": _stack(["Plot!fleetspeed", "StateTransitions!fleetstate"])}]
    for d in drives:
        panels = drive_panels(d, prefix)
        config.update(panels)
        ids = list(panels)
        tabs.append({"title": f"drive {d}", "layout": {"first": _stack(ids[:3]), "second": _stack(ids[3:]),
                                                      "direction": "row", "splitPercentage": 50}})
    config["Tab!fluxtrack"] = {"activeTabIdx": 0, "tabs": tabs}
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": "Tab!fluxtrack"}


def dumps(obj: dict[str, Any]) -> str:
    return json.dumps(obj, indent=1) + "\n"


if __name__ == "__main__":
    print(dumps(layout()), end="")
