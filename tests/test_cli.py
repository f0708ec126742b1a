"""The ``rrte`` command line: cheap to import and to ask for help, every subcommand reachable."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline import cli

#: what a subcommand may import, but neither ``import pipeline.cli`` nor ``rrte --help``
HEAVY = ("numba", "cv2", "matplotlib", "snakemake", "scipy", "skimage", "emcee", "nlopt", "h5py")

PROBE = """
import sys
from pipeline import cli
try:
    cli.main({argv!r})
except SystemExit:
    pass
print("HEAVY:", *[m for m in {heavy!r} if m in sys.modules])
"""


def probe(argv: list[str] | None) -> tuple[str, list[str]]:
    """Output of ``rrte ARGV`` (or of only importing pipeline.cli when *argv* is None) in a fresh
    interpreter, and the heavy modules it left imported."""
    code = PROBE.format(argv=argv, heavy=HEAVY)
    if argv is None:
        code = code.replace("    cli.main(None)", "    pass")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    head, _, last = r.stdout.rpartition("HEAVY:")
    return head, last.split()


@pytest.mark.parametrize("argv", [None, ["--help"], ["--version"]])
def test_import_and_top_level_help_load_no_heavy_module(argv):
    out, heavy = probe(argv)
    assert heavy == [], (argv, heavy)
    if argv == ["--help"]:
        # every subcommand listed, with its one-line help, and no reStructuredText markup
        for name, (_, help_) in cli.COMMANDS.items():
            assert name in out and help_.split()[0] in out
        assert "``" not in out and "The rrte command" in out


def test_a_subcommand_help_loads_only_its_own_module():
    out, heavy = probe(["fit", "--help"])
    assert "--config" in out and "matplotlib" not in heavy, heavy


def test_every_subcommand_parses_and_has_a_command():
    parser = cli.build_parser(load_all=True)
    sub = next(a for a in parser._actions if isinstance(a, cli._LazySubcommands))
    assert set(sub.choices) == set(cli.COMMANDS)
    for name, p in sub.choices.items():
        assert callable(p.get_default("_command")), name
        assert "``" not in p.format_help(), name
    # lazily: parsing a subcommand adds its arguments on the way
    args = cli.build_parser().parse_args(["trace", "c.yaml", "-o", "p.csv"])
    assert args.subcommand == "trace" and args.output == "p.csv" and callable(args._command)


def test_unknown_subcommand_and_missing_arguments_exit_2(capsys):
    for argv in (["no_such_stage"], ["fit"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
    assert "the following arguments are required" in capsys.readouterr().err
