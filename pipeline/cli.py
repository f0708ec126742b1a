"""The ``rrte`` command: one subcommand per pipeline stage.

Exit codes (DESIGN.md): 0 success, 2 bad input or config, 3 no beam found, 1 anything else.
Errors are printed as one sentence on stderr, without a traceback (set RRTE_DEBUG=1 to see it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import traceback

from . import __version__
from .atomic import disk_full
from .errors import NotBuiltError, RrteError

# subcommand -> (module, one-line help). Each module provides add_arguments(parser) and
# command(args) -> int; a module that does not exist yet makes its subcommand say so.
COMMANDS = {
    "simulate": ("pipeline.render.render", "render an OpenEXR image of a config's scene (RRTE photon mapping)"),
    "trace": ("pipeline.workflow.trace", "write the laser path through the tank for a config as CSV"),
    "calibrate": ("pipeline.measure.calibration", "camera intrinsics from ChArUco board photos"),
    "extract": ("pipeline.measure.centerline", "sub-pixel beam centerline from an image"),
    "fit": ("pipeline.infer.fit", "maximum a posteriori diffusion-profile parameters (nlopt)"),
    "sample": ("pipeline.infer.sample", "posterior of the diffusion-profile parameters (emcee)"),
    "report": ("pipeline.workflow.report", "HTML beam-fit report"),
    "bench": ("pipeline.workflow.bench", "measure a hot path against its baseline; prints JSON"),
    "compile": ("pipeline.workflow.compile", "compile the Numba kernels into their cache before parallel work"),
}


def _load(module: str):
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise
    if not hasattr(mod, "command") or not hasattr(mod, "add_arguments"):
        return None
    return mod


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``rrte`` with all subcommands."""
    parser = argparse.ArgumentParser(prog="rrte", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"rrte {__version__}")
    sub = parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    for name, (module, help_) in COMMANDS.items():
        mod = _load(module)
        p = sub.add_parser(name, help=help_ + ("" if mod else " (not built yet)"), description=help_)
        if mod is not None:
            mod.add_arguments(p)
            p.set_defaults(_command=mod.command)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            p.set_defaults(_command=_not_built(name))
    return parser


def _not_built(name: str):
    def command(args: argparse.Namespace) -> int:
        raise NotBuiltError(f"rrte {name}: this stage is not built yet.")
    return command


def _quiet_interrupt_in_workers() -> None:
    """Forked workers (sampler pool, compile pool) ignore Ctrl-C: the main process gets it too,
    stops them and says so in one line, instead of one KeyboardInterrupt traceback a worker."""
    global _FORK_HOOK
    if not _FORK_HOOK:
        os.register_at_fork(after_in_child=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        _FORK_HOOK = True


_FORK_HOOK = False


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rrte`` console script."""
    _quiet_interrupt_in_workers()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "subcommand", None):
        parser.print_help()
        return 2
    try:
        return int(args._command(args) or 0)
    except RrteError as exc:
        print(f"rrte {args.subcommand}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"rrte {args.subcommand}: interrupted.", file=sys.stderr)
        return 130
    except OSError as exc:
        if not disk_full(exc):
            return _internal(args, exc)
        what = f"{exc.filename}: cannot be written" if exc.filename else "an output cannot be written"
        print(f"rrte {args.subcommand}: {what}: no room on the disk ({exc.strerror or 'no space left'}); "
              "free some space and rerun.", file=sys.stderr)
        return 2
    except Exception as exc:  # anything unexpected: exit 1, one line, traceback on demand
        return _internal(args, exc)


def _internal(args: argparse.Namespace, exc: Exception) -> int:
    if os.environ.get("RRTE_DEBUG"):
        traceback.print_exception(exc)
    print(f"rrte {args.subcommand}: internal error: {exc.__class__.__name__}: {exc}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
