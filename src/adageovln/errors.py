"""The project's errors for bad input: one type per kind of input, each message naming the input
(file, field or flag), what is wrong with it and how to fix it.

The `adageovln` command prints any `InputError` as one line on stderr and exits with status 2
(`adageovln.cli.main`); the traceback is shown only with `--debug`. Every other exception is a
bug and keeps its traceback.

The kinds also derive from the built-in type a caller would have caught before they existed
(`ValueError` for all; `KeyError` for an unknown config key; `FileNotFoundError`,
`FileExistsError` and `ImportError` where the input is a missing file, an occupied folder or a
missing optional dependency).
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input to the project (the base of every kind below)."""

    def __str__(self) -> str:  # KeyError and OSError would otherwise quote or decorate the message
        return str(self.args[0]) if self.args else ""


class ConfigError(InputError, KeyError):
    """A configuration file, field or flag value: not an object, an unknown key (the message names
    the closest valid one), a value of the wrong type or out of its range."""


class CheckpointError(InputError):
    """A checkpoint folder or file that is incomplete, damaged or of another architecture."""


class CheckpointNotFound(CheckpointError, FileNotFoundError):
    """A checkpoint folder or file that does not exist."""


class DatasetError(InputError):
    """An episode, ground-truth or trajectory file (or a world build request) that cannot be used."""


class DatasetNotFound(DatasetError, FileNotFoundError):
    """An episode, ground-truth or trajectory file that does not exist."""


class RunNotFound(InputError, FileNotFoundError):
    """A run or suite folder (or the summary in it) that does not exist or is not one."""


class RunFolderError(InputError, FileExistsError):
    """An output folder that holds another run, results that would be overwritten, or other files."""


class DependencyError(InputError, ImportError):
    """An optional dependency that is not installed; the message says what installs it."""
