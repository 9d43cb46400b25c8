"""The ``spintrack`` command (spec/cli.md).

Exit status 0 on success, 2 for bad input or usage (a message naming file,
line and reason on standard error), 1 for anything else. The outputs of a call
are written together or not at all (:func:`main`).

Heavy modules (jax, skyfield) are imported inside the commands, so
``spintrack --help`` starts quickly.
"""
from __future__ import annotations

import argparse
import sys

from spintrack import __version__
from spintrack.filters.cli import campaign, demo, export, identify, navigate, report, simulate, solve, track
from spintrack.filters.cli.common import EXIT_FAILURE, EXIT_INPUT, UsageError, check_paths, prepare_outputs

COMMANDS = (simulate, demo, identify, solve, track, report, navigate, export, campaign)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spintrack",
        description="Attitude of a spinning spacecraft from sensor transit times (ATS-III SCNS).",
        epilog="Formats: docs/formats.md. Examples: docs/cli.md.",
    )
    parser.add_argument("--version", action="version", version=f"spintrack {__version__}",
                        help="print the installed version (importlib.metadata) and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    # Every command lives in its own module, spintrack/filters/cli/<name>.py, with
    # ``register(subparsers)`` (importing them must not import jax). ``parser.commands`` keeps each
    # command's parser, in order (argparse has no public accessor for them; cli/reference.py reads it).
    parser.commands = {}
    add_parser = sub.add_parser

    def add_command(name, **kwargs):
        parser.commands[name] = add_parser(name, **kwargs)
        return parser.commands[name]

    sub.add_parser = add_command
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one call. Its outputs form one :class:`spintrack.models.atomic.OutputSet`: every output path is
    checked and staged before anything is computed (:func:`spintrack.filters.cli.common.prepare_outputs`),
    and the outputs are renamed into place together when the command returns 0; on any error, on an exit
    status other than 0 and on SIGINT/SIGTERM/SIGHUP none of them is written and no temporary file stays."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: 2 for usage errors, 0 for --help
        return int(exc.code or 0)
    from spintrack.models.atomic import Aborted, OutputError, OutputPathError, OutputSet, handle_signals
    from spintrack.models.errors import InputError

    args.dispatch = main          # a command that runs others (demo) calls back through the parser
    try:
        with handle_signals(), OutputSet() as outputs:
            args.outputs = outputs
            check_paths(args)
            prepare_outputs(args, outputs)
            rc = int(args.func(args) or 0)
            if rc != 0:
                outputs.discard()
        return rc
    except InputError as exc:
        print(f"spintrack: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except (UsageError, OutputPathError) as exc:
        print(f"spintrack: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OutputError as exc:    # a full disk, an I/O error: nothing of the call was written
        print(f"spintrack: error: {exc} (no output written)", file=sys.stderr)
        return EXIT_FAILURE
    except Aborted as exc:
        import signal

        how = "interrupted" if exc.signum == signal.SIGINT else "terminated"
        print(f"spintrack: {how} ({exc}); no output written", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("spintrack: interrupted; no output written", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:  # noqa: BLE001 - the last line of defence
        signum = getattr(getattr(args, "outputs", None), "signum", None)
        if signum is not None:    # a signal stopped the call; what failed afterwards is its consequence
            import signal

            how = "interrupted" if signum == signal.SIGINT else "terminated"
            print(f"spintrack: {how} ({signal.Signals(signum).name}); no output written", file=sys.stderr)
            return EXIT_FAILURE
        print(f"spintrack: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE


# ----------------------------------------------------------------- commands


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
