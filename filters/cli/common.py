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


def check_paths(args) -> None:
    """Refuse a call whose output would overwrite one of its inputs or another of its outputs (a solution
    written over its tape, a truth over the tape it describes): ``args.paths = (input names, output names)``,
    set by each command; ``-`` (a standard stream) and unset options are skipped. Raises :class:`UsageError`
    (exit 2) before anything is read or written."""
    import os
    from pathlib import Path

    inputs, outputs = getattr(args, "paths", ((), ()))

    def values(name):
        v = getattr(args, name, None)
        items = v if isinstance(v, (list, tuple)) else [v]
        return [str(x) for x in items if x not in (None, "", "-")]

    def key(path):
        return os.path.normcase(str(Path(path).expanduser().resolve()))

    seen = {}
    for name in inputs:
        for v in values(name):
            seen.setdefault(key(v), (name, v))
    for name in outputs:
        for v in values(name):
            k = key(v)
            if k in seen:
                other, given = seen[k]
                raise UsageError(f"--{name.replace('_', '-')} {v}: the same file as {other} {given}; refusing to "
                                 f"overwrite it (choose another output path)")
            seen[k] = (f"--{name.replace('_', '-')}", v)
