"""The rrte command: one subcommand per pipeline stage.

Exit codes (DESIGN.md): 0 success, 2 bad input or config, 3 no beam found, 1 anything else.
Errors are printed as one sentence on stderr, without a traceback (set RRTE_DEBUG=1 to see it).

A subcommand's module (and with it Numba, OpenCV, matplotlib, ...) is imported only when that
subcommand is parsed (:class:`_LazySubcommands`), so ``rrte --help`` and ``import pipeline.cli``
stay cheap.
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
    "export": ("pipeline.infer.export", "posterior as an ArviZ InferenceData NetCDF file"),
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


class _LazySubcommands(argparse._SubParsersAction):
    """Subparsers whose arguments are added when their subcommand is met on the command line.

    Each subparser is empty until then; this action imports the chosen subcommand's module and
    lets it add its arguments just before argparse hands it the rest of the command line.
    """

    def __call__(self, parser, namespace, values, option_string=None):
        name = values[0]
        sub = self._name_parser_map.get(name)
        if sub is not None and not getattr(sub, "_rrte_filled", False):
            _fill(sub, name)
        super().__call__(parser, namespace, values, option_string)


def _fill(p: argparse.ArgumentParser, name: str) -> None:
    """Import subcommand *name*'s module and add its arguments to its parser *p*."""
    mod = _load(COMMANDS[name][0])
    if mod is not None:
        mod.add_arguments(p)
        p.set_defaults(_command=mod.command)
    else:
        p.description = f"{COMMANDS[name][1]} (not built yet)"
        p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        p.set_defaults(_command=_not_built(name))
    p._rrte_filled = True


def build_parser(load_all: bool = False) -> argparse.ArgumentParser:
    """The argument parser of ``rrte`` with all subcommands.

    Parameters
    ----------
    load_all : bool
        Import every subcommand's module now and add its arguments (default: only that of the
        subcommand being parsed, when it is parsed).
    """
    parser = argparse.ArgumentParser(prog="rrte", description=__doc__.splitlines()[0])
    parser.register("action", "parsers", _LazySubcommands)
    parser.add_argument("--version", action="version", version=f"rrte {__version__}")
    sub = parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    for name, (_, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if load_all:
            _fill(p, name)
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
