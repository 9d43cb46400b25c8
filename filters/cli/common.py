"""What every command module shares: exit codes, the usage error (spec/cli.md), reading a truth document."""

EXIT_OK, EXIT_FAILURE, EXIT_INPUT = 0, 1, 2


class UsageError(Exception):
    """Bad command-line usage (exit 2)."""


def read_truth(path) -> dict:
    """A ``spintrack-truth/1`` document (``--truth``); an InputError if the file is not one."""
    from spintrack.models.errors import InputError, read_json

    truth = read_json(path)
    if truth.get("format") != "spintrack-truth/1":
        raise InputError(path, None, "not a spintrack-truth/1 document")
    return truth
