"""The shipped scenes do what their configs say: traced with the ODE tracer (every Fresnel branch)
and, independently, with the exact stratified solver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline import config
from pipeline.optics import scene, stratified, tracer

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _bottom_events(events: list[dict], sc: scene.Scene) -> list[dict]:
    """Events on the liquid's bottom face (liquid -> glass across z = 0)."""
    liquid = sc.names.index("liquid")
    return [e for e in events if e["region_from"] == liquid and e["axis"] == 2 and abs(e["position"][2]) < 1e-9]


def _trace(name: str):
    cfg = config.load(CONFIGS / f"{name}.yaml")
    sc = scene.tank_scene(cfg)
    paths = tracer.trace_branches(sc, cfg["laser"]["position"], cfg["laser"]["direction"],
                                  tracer.settings_from_config(cfg))
    return cfg, sc, paths


def test_bending_beam_turns_in_the_gradient_and_never_touches_the_bottom():
    cfg, sc, paths = _trace("bending")
    main = paths[0]
    # the beam never reaches the bottom glass (only the ~4 % the far wall reflects back does, on
    # its way back through the gradient)
    assert not _bottom_events(main.event_table(), sc), [e["position"] for e in main.event_table()]
    assert main.weight[-1] > 0.9
    L = cfg["tank"]["inner_length"]
    inside = (main.points[:, 0] > 0) & (main.points[:, 0] < L)
    dz = main.directions[inside, 2]
    # it rises after the entry, turns over inside the liquid and leaves going down
    assert dz[0] > 0 and dz[-1] < 0
    top = np.argmax(main.points[inside, 2])
    assert 0 < main.points[inside][top, 0] < L
    # ... through the far wall, well above the bottom
    liquid = sc.names.index("liquid")
    leave = [e for e in main.event_table() if e["region_from"] == liquid]
    assert len(leave) == 1 and leave[0]["axis"] == 0 and leave[0]["position"][0] == pytest.approx(L)
    assert leave[0]["position"][2] > 0.02
    # the exact stratified solver agrees: one exit from the liquid, through the far wall
    sp = stratified.trace_stratified(sc, np.asarray(cfg["laser"]["position"], float),
                                     np.asarray(cfg["laser"]["direction"], float))
    ex = [e for e in sp.events if e["region_from"] == liquid]
    assert len(ex) == 1 and ex[0]["axis"] == 0
    assert ex[0]["pos"][2] == pytest.approx(leave[0]["position"][2], abs=1e-6)


@pytest.mark.parametrize("name", ["bouncing_330", "bouncing_258"])
def test_bouncing_beams_do_reach_the_bottom(name):
    # the contrast that makes the test above mean something: the same tank, lower lasers bounce
    _, sc, paths = _trace(name)
    assert _bottom_events(paths[0].event_table(), sc)
