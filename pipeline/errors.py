"""Exceptions that the CLI turns into exit codes (see DESIGN.md, "Contracts between stages")."""

from __future__ import annotations

import os


class RrteError(Exception):
    """Base class; exit code 1."""

    exit_code = 1


class InputError(RrteError):
    """Bad input or config: exit code 2, one sentence naming the file, key or line."""

    exit_code = 2


class NoBeamError(RrteError):
    """No laser beam found in an image: exit code 3."""

    exit_code = 3


class NotBuiltError(RrteError):
    """A subcommand whose stage is not implemented yet: exit code 1."""

    exit_code = 1


def read_text_input(path: str | os.PathLike[str], what: str) -> str:
    """The text of an input file, or an :class:`InputError` naming it and ``what`` it is
    (missing, unreadable, not UTF-8): the one way stages read small text inputs."""
    from pathlib import Path

    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.__class__.__name__}).") from None
