"""Exceptions that the CLI turns into exit codes (see DESIGN.md, "Contracts between stages")."""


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
