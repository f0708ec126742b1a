"""``rrte trace CONFIG -o path.csv``: the laser path through the tank, every Fresnel branch."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from .. import __version__, config
from ..atomic import atomic_path, check_writable
from ..optics import scene, tracer

DEFAULT_CONFIG = config.DEFAULT_CONFIG

COLUMNS = ["branch", "parent", "point", "x_m", "y_m", "z_m", "dx", "dy", "dz", "s_m", "opl_m",
           "fresnel_weight", "transmittance"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG),
                        help="scene config (default: the paper's bouncing beam, laser at 3.30 cm)")
    parser.add_argument("-o", "--output", required=True, help="CSV of the path points")
    parser.add_argument("--events", help="also write the interface events as JSON here")
    parser.add_argument("--main-only", action="store_true", help="trace only the dominant branch")


def write_paths_csv(path: str | Path, paths: list[tracer.Path]) -> None:
    """Write every branch's polyline, one row per point, atomically."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for b, p in enumerate(paths):
            tr = p.transmittance
            for i in range(len(p.points)):
                w.writerow([b, p.parent, i, *(f"{v:.12g}" for v in p.points[i]),
                            *(f"{v:.12g}" for v in p.directions[i]), f"{p.s[i]:.12g}",
                            f"{p.opl[i]:.12g}", f"{p.weight[i]:.6g}", f"{tr[i]:.6g}"])


def command(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    check_writable(args.output)
    if args.events:
        check_writable(args.events)
    sc = scene.tank_scene(cfg)
    settings = tracer.settings_from_config(cfg)
    if args.main_only:
        paths = [tracer.trace(sc, cfg["laser"]["position"], cfg["laser"]["direction"], settings)]
    else:
        paths = tracer.trace_branches(sc, cfg["laser"]["position"], cfg["laser"]["direction"], settings)
    write_paths_csv(args.output, paths)
    if args.events:
        from ..physics.index_table import record_for

        doc = dict(config=cfg, software=f"rrte {__version__}", regions=sc.names,
                   index_table=record_for(cfg["medium"], cfg["tank"]["liquid_height"]),
                   branches=[dict(parent=p.parent, status=p.status, events=p.event_table(),
                                  length_m=float(p.s[-1])) for p in paths])
        with atomic_path(args.events) as tmp:
            tmp.write_text(json.dumps(doc, indent=1))
    main = paths[0]
    print(f"{args.output}: {len(paths)} branch(es); main branch {len(main.points)} points, "
          f"{len(main.events)} events, {main.s[-1]:.4f} m, ended: {main.status}")
    return 0
