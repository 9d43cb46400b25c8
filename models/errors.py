"""The one error type for bad input.

Every reader (tapes, configurations, scenarios) raises :class:`InputError`
naming the file, the line (or ``None`` when the problem is not on one line)
and the reason. The command line turns it into a message on standard error
and exit status 2, and writes no output file.
"""
from __future__ import annotations


class InputError(Exception):
    """Bad input: ``path:line: reason``."""

    def __init__(self, path, line, reason):
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")


def read_json(path):
    """The JSON document in ``path``; a missing file or invalid JSON is an :class:`InputError`
    naming the file (and the line of a syntax error)."""
    import json

    try:
        with open(path, encoding="utf-8") as fh:
            return json.loads(fh.read())
    except FileNotFoundError:
        raise InputError(path, None, "no such file") from None
    except UnicodeDecodeError as exc:
        raise InputError(path, None, f"not UTF-8 text: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, exc.lineno, f"not valid JSON: {exc.msg}") from None
