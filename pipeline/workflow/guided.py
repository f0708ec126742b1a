"""The workflow's extract <-> fit iteration (issue 16): the photos are extracted from the image
alone, fitted, extracted again with the fit's MAP curve as guide (``rrte extract --guide
fit.json``: pipeline.measure.centerline.guide decides which segments are the beam), and fitted
again on the guided centerlines, which sampling and the report then use.

``python -m pipeline.workflow.guided fit GUIDED.csv... --unguided CSV... --first-fit fit.json -c
CONFIG -o fit_guided.json`` is that second fit.  The iteration stops where it cannot change
anything: when every guided centerline equals its unguided one (the guide rejected nothing the
image-only extraction kept), the first fit is the fit of the guided centerlines too and is copied
byte for byte, with no second nlopt run.
Otherwise ``rrte fit`` runs on the guided centerlines.

One round: the guide only selects which segments are the beam, the points are measured from the
image the same way with or without it, so the loop has converged once the selection stops
changing.  On data_synthetic/lab_series the first guided round already leaves every centerline
as it was (the guide rejects one off-beam segment per photo, 12-17 ridge points, that the
image-only linking had left out too), so the workflow copies the fit.  Where the guide does
change a centerline, the guided fit is used as it is: a second guided extraction is not run
(docs/extraction.md, "In the workflow").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from ..atomic import atomic_path
from ..errors import InputError, RrteError


def same_centerlines(guided: Sequence[str | Path], unguided: Sequence[str | Path]) -> bool:
    """Whether each guided centerline CSV holds exactly the rows of its unguided one.

    The CSVs are compared byte for byte: ``rrte extract`` writes the same points with the same
    formatting, so equal bytes mean equal measurements (the sidecars differ in ``info.guide`` only).

    Raises
    ------
    InputError
        The lists differ in length or a file cannot be read.
    """
    if len(guided) != len(unguided):
        raise InputError(f"guided fit: {len(guided)} guided centerlines but {len(unguided)} unguided ones.")
    for g, u in zip(guided, unguided):
        try:
            if Path(g).read_bytes() != Path(u).read_bytes():
                return False
        except OSError as exc:
            raise InputError(f"guided fit: cannot read {exc.filename} ({exc.strerror}).") from None
    return True


def guide_photo_option(config_path: str | Path, k: int) -> str:
    """The ``rrte extract`` option saying which time photo ``k`` of an experiment is guided at:
    ``--guide-photo k`` (its entry of ``fit.times``, the workflow lists the photos in that order),
    or nothing where the config gives ``fit.start_time``: extract then takes the photo's capture
    time less the start time, as ``rrte fit`` does."""
    from ..config import read_yaml
    data = read_yaml(config_path)[0]
    fit = (data.get("fit") if isinstance(data, dict) else None) or {}
    return "" if fit.get("start_time") else f"--guide-photo {int(k)}"


def guided_fit(guided: Sequence[str | Path], unguided: Sequence[str | Path], first_fit: str | Path,
               config: str | Path, output: str | Path) -> int:
    """Write the fit of the guided centerlines to ``output``: a copy of ``first_fit`` when they equal
    the unguided ones, else ``rrte fit``'s result.  Returns ``rrte fit``'s exit status (0: converged,
    1: not), or the copied fit's (0 when it converged)."""
    guided = [str(p) for p in guided]
    if same_centerlines(guided, unguided):
        # a byte copy: the chain rrte sample records the fit's sha256 in (pipeline.infer.chain) is
        # then the same with the iteration on or off, so a chain sampled before is continued
        try:
            raw = Path(first_fit).read_bytes()
            converged = bool(json.loads(raw).get("converged"))
        except (OSError, ValueError, AttributeError) as exc:
            raise InputError(f"{first_fit}: cannot read the first fit ({exc}).") from None
        with atomic_path(output) as tmp:
            Path(tmp).write_bytes(raw)
        print(f"{output}: the guided centerlines equal the unguided ones; copied {first_fit} (no second fit)")
        return 0 if converged else 1
    from ..cli import main as rrte
    print(f"{output}: the guide changed the centerlines; fitting them again")
    return rrte(["fit", *guided, "-c", str(config), "-o", str(output)])


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pipeline.workflow.guided fit ...``; exit 2 on bad input."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.workflow.guided",
                                 description="the workflow's fit of the guided centerlines")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("fit", help="fit the guided centerlines, or copy the first fit when they equal the unguided ones")
    p.add_argument("guided", nargs="+", help="centerline CSVs of rrte extract --guide")
    p.add_argument("--unguided", nargs="+", required=True, help="the same photos' centerline CSVs without a guide")
    p.add_argument("--first-fit", required=True, help="rrte fit's result on the unguided centerlines (the guide)")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("-o", "--output", required=True)
    args = ap.parse_args(argv)
    try:
        return guided_fit(args.guided, args.unguided, args.first_fit, args.config, args.output)
    except RrteError as exc:
        print(f"pipeline.workflow.guided {args.cmd}: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
