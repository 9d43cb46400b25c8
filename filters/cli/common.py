"""What every command module shares: exit codes, the usage error (spec/cli.md), reading a truth document."""

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_INPUT = 2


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


def _option(name: str) -> str:
    return name if name in ("tapes", "tape", "input", "solution", "scenario") else f"--{name.replace('_', '-')}"


def prepare_outputs(args, outputs) -> None:
    """Check and stage every output of the call before anything is computed: the output names of
    ``args.paths`` (``args.out_dirs`` names those that are folders). A file's folder must exist and take a
    new file, and a file must not be a folder; an output folder is created when the call succeeds, and
    only if its parent exists. Stale temporary files of the same outputs (a killed call's) are removed.
    Raises :class:`UsageError` (exit 2) naming the option, the path and the reason; ``-`` is skipped."""
    from spintrack.models.atomic import OutputPathError

    _, names = getattr(args, "paths", ((), ()))
    folders = set(getattr(args, "out_dirs", ()))
    for name in names:
        value = getattr(args, name, None)
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if v in (None, "", "-"):
                continue
            try:
                if name in folders:
                    outputs.directory(v)
                else:
                    outputs.reserve(v)
            except OutputPathError as exc:
                raise UsageError(f"{_option(name)} {v}: {exc.reason}") from None


def output_folder(args, name: str):
    """The folder to write output folder ``args.<name>`` into: the call's staging folder of it
    (:meth:`spintrack.models.atomic.OutputSet.directory`), renamed into place when the call succeeds."""
    from pathlib import Path

    outputs = getattr(args, "outputs", None)
    value = getattr(args, name)
    if outputs is None:                   # called from Python without the command's set
        Path(value).mkdir(exist_ok=True)
        return Path(value)
    return outputs.directory(value)


def aem_sampling(step_s: float, tape=None, tape_path=None, span_s=None) -> int:
    """Refuse an ``--aem-step`` that is not finite and > 0 (:class:`UsageError`), and a tape (or a span)
    whose samples at that step would be over the caps of :func:`spintrack.filters.io.ccsds.check_sampling`
    (:class:`spintrack.models.errors.InputError` naming the tape): checked before anything is computed."""
    from spintrack.filters.io import ccsds as export
    from spintrack.models.errors import InputError

    try:
        export.check_sampling(0.0, 0.0, step_s, names=("0", "0", "--aem-step"))
    except export.SamplingError as exc:
        raise UsageError(str(exc)) from None
    if tape is None and span_s is None:
        return 1
    span = span_s if span_s is not None else (float(tape.t.max()) if len(tape) else 0.0)
    try:
        return export.check_sampling(0.0, span, step_s, names=("0", "the span", "--aem-step"))
    except export.SamplingError as exc:
        raise InputError(tape_path or "<stdin>", None, f"--aem: {exc}") from None
