"""Console transcripts and checked numbers in docs/*.md, run as printed (issue 17: docs that cannot drift).

A page's ```` ```console ```` blocks are terminal sessions: a line ``$ COMMAND`` (continued while it ends
with a backslash) is followed by what the command prints, standard output and standard error together as
on a terminal. Every block of a page runs in order in one empty working directory, so a page must make the
files it uses (bundled data is named: ``--config ats3-scns``, ``simulate ats3-day269``).

``spintrack`` commands run in this process through :func:`spintrack.filters.cli.command.main` (no start-up
per command); a command reading standard input (``-``) and every other command (``head``, ``ls``, ``cat``,
pipes) run in ``bash`` with the virtual environment's ``bin`` first on ``PATH``. ``echo $?`` prints the
previous command's exit status; ``NAME=value`` sets a variable for the later commands.

Comparison, line by line: text exactly (trailing spaces ignored); integers exactly; decimals within the
fence's relative tolerance (```` ```console rel=1e-2 ````, default 1e-3), which allows for the last digits
of a least-squares solution on another BLAS, never for a changed count; wall times (``in 2.9 s``,
``converged, 5.5 s``) match any time. A line ``...`` stands for any number of lines; ``...`` inside a
line for any text.

Prose numbers are checked too: ``25.8<!-- check solution.json:rms_residual_us -->`` says the number is the
value at that key path of a JSON file the page's commands wrote (``*3600`` after the path scales it), to
the number's printed decimals (one unit in the last place); ``<!-- check report/report.md -->`` (a
non-JSON file) or ``<!-- check $ -->`` (the page's command output) says the number appears there as
printed (its sign aside).

A code block right after the line ``<!-- file NAME -->`` is written to ``NAME`` in the working directory
when the page reaches it, so a later ``$ python NAME`` runs the script the reader sees.

``python -m tests.doc_transcripts --update docs/cli.md`` rewrites the outputs and checked numbers that
differ with what the commands print now (blocks with ``...`` lines are reported, not rewritten): for a
deliberate change of output; review the diff before committing it.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```console([^\n]*)\n(.*?)^```[ \t]*$", re.S | re.M)
FILE_FENCE = re.compile(r"^<!-- file (\S+) -->\n```[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d+|\d+)(?:[eE][-+]?\d+)?(?![\w])")
TIMING = re.compile(r"(?:(?<=\bin )|(?<=, ))\d+(?:\.\d+)? s\b")
CHECK = re.compile(r"(" + NUMBER.pattern + r")<!-- check ([^>]*?) -->")
DEFAULT_REL = 1e-3


@dataclass
class Step:
    """One ``$`` command of a block: its text, the expected output lines, where it sits on the page."""
    command: str
    expected: list
    first_line: int                 # 0-based line of the page where the command starts
    output_lines: tuple = (0, 0)    # [start, stop) lines of the expected output on the page


@dataclass
class Block:
    steps: list
    rel: float
    start: int = 0                  # offset of the block in the page


@dataclass
class FileBlock:
    """A code block after ``<!-- file NAME -->``: written into the working directory when the page reaches it."""
    name: str
    text: str
    start: int = 0


def page_blocks(text: str) -> list:
    """The page's console blocks, with each step's place on the page (for messages and ``--update``)."""
    blocks = []
    for match in FENCE.finditer(text):
        options = dict(kv.split("=", 1) for kv in match.group(1).split())
        start_line = text.count("\n", 0, match.start(2))
        lines = match.group(2).split("\n")[:-1] if match.group(2).endswith("\n") else match.group(2).split("\n")
        steps, i = [], 0
        while i < len(lines):
            if not lines[i].startswith("$ "):
                raise ValueError(f"line {start_line + i + 1}: output before the first '$ ' command")
            first, command = i, lines[i][2:]
            while command.endswith("\\"):
                i += 1
                command = command[:-1] + " " + lines[i].strip()
            i += 1
            out_start = i
            while i < len(lines) and not lines[i].startswith("$ "):
                i += 1
            out_stop = i
            while out_stop > out_start and not lines[out_stop - 1].strip():
                out_stop -= 1
            steps.append(Step(command, lines[out_start:out_stop], start_line + first,
                              (start_line + out_start, start_line + out_stop)))
        blocks.append(Block(steps, float(options.get("rel", DEFAULT_REL)), match.start()))
    return blocks


def page_items(text: str) -> list:
    """Console blocks and file blocks in page order."""
    files = [FileBlock(m.group(1), m.group(2), m.start()) for m in FILE_FENCE.finditer(text)]
    return sorted(page_blocks(text) + files, key=lambda b: b.start)


# ------------------------------------------------------------------ comparison


def _line_pattern(expected: str):
    """A regex for one expected line (numbers captured, ``...`` any text, wall times any time)."""
    parts, numbers, pos = [], [], 0
    expected = expected.rstrip()
    token = re.compile(r"(?P<ellipsis>\.\.\.)|(?P<time>" + TIMING.pattern + ")|(?P<number>" + NUMBER.pattern + ")")
    for m in token.finditer(expected):
        parts.append(re.escape(expected[pos:m.start()]))
        if m.lastgroup == "ellipsis":
            parts.append(".*?")
        elif m.lastgroup == "time":
            parts.append(r"\d+(?:\.\d+)? s")
        else:
            parts.append("(" + NUMBER.pattern + ")")
            numbers.append(m.group(0))
        pos = m.end()
    parts.append(re.escape(expected[pos:]))
    return re.compile("".join(parts) + r"\s*\Z"), numbers


def line_matches(actual: str, expected: str, rel: float) -> bool:
    """Whether one printed line matches one expected line (module docstring's rules)."""
    pattern, numbers = _line_pattern(expected)
    m = pattern.match(actual.rstrip())
    if not m:
        return False
    for got, want in zip(m.groups(), numbers):
        if not any(c in want for c in ".eE"):
            if got != want:
                return False
        elif not (float(got) == float(want) or math.isclose(float(got), float(want), rel_tol=rel)):
            return False
    return True


def output_matches(actual: list, expected: list, rel: float) -> bool:
    """Whether printed lines match expected lines; an expected line ``...`` matches any run of lines."""
    memo = {}

    def match(i, j):
        if (i, j) in memo:
            return memo[i, j]
        if j == len(expected):
            ok = i == len(actual)
        elif expected[j].strip() == "...":
            ok = any(match(k, j + 1) for k in range(i, len(actual) + 1))
        else:
            ok = i < len(actual) and line_matches(actual[i], expected[j], rel) and match(i + 1, j + 1)
        memo[i, j] = ok
        return ok

    return match(0, 0)


# ------------------------------------------------------------------ running


@dataclass
class Session:
    """The state shared by a page's commands: working directory, variables, last exit status."""
    workdir: Path
    variables: dict = field(default_factory=dict)
    status: int = 0
    outputs: list = field(default_factory=list)

    def environment(self) -> dict:
        env = dict(os.environ)
        env.update(self.variables)
        env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
        env["COLUMNS"] = "80"
        return env

    def run(self, command: str) -> str:
        """Run one ``$`` command; return what it printed (stdout and stderr, as a terminal shows them)."""
        words = shlex.split(command, comments=True)
        if words == ["echo", "$?"]:
            return f"{self.status}\n"
        if len(words) == 1 and re.fullmatch(r"[A-Za-z_]\w*=.*", words[0]):
            name, value = words[0].split("=", 1)
            self.variables[name] = os.path.expandvars(value) if "$" in value else value
            return ""
        words = [self._expand(w) for w in words]
        if words and words[0] == "spintrack" and "|" not in words and "<" not in words and "-" not in words:
            text, self.status = self._spintrack(words[1:])
        else:
            text, self.status = self._bash(command)
        self.outputs.append(text)
        return text

    def _expand(self, word: str) -> str:
        return re.sub(r"\$(\w+)|\$\{(\w+)\}", lambda m: self.variables.get(m.group(1) or m.group(2), m.group(0)), word)

    def _spintrack(self, argv: list):
        from spintrack.filters.cli.command import main

        stdout_file = None
        keep_stderr = True
        args = []
        it = iter(argv)
        for w in it:
            if w == ">":
                stdout_file = next(it)
            elif w.startswith(">") and len(w) > 1 and not w.startswith(">>"):
                stdout_file = w[1:]
            elif w == "2>/dev/null":
                keep_stderr = False
            elif w == "2>&1":
                continue
            else:
                args.append(w)
        terminal = io.StringIO()
        out = io.StringIO() if stdout_file else terminal
        err = terminal if keep_stderr else io.StringIO()
        old_cwd, old_columns = os.getcwd(), os.environ.get("COLUMNS")
        os.chdir(self.workdir)
        os.environ["COLUMNS"] = "80"
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                status = main(args)
        finally:
            os.chdir(old_cwd)
            if old_columns is None:
                os.environ.pop("COLUMNS", None)
            else:
                os.environ["COLUMNS"] = old_columns
        if stdout_file:
            (self.workdir / stdout_file).write_text(out.getvalue())
        return terminal.getvalue(), status

    def _bash(self, command: str):
        done = subprocess.run(["bash", "-c", command + " 2>&1"], cwd=self.workdir, env=self.environment(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        return done.stdout, done.returncode


@dataclass
class Problem:
    line: int          # 1-based page line
    why: str
    actual: list | None = None
    step: Step | None = None
    span: tuple | None = None     # a checked number's place in the page text


def run_page(path: Path, workdir: Path) -> list:
    """Run every console block of a page and check its numbers; the problems found (empty: the page holds)."""
    text = path.read_text(encoding="utf-8")
    session = Session(Path(workdir))
    problems = []
    for block in page_items(text):
        if isinstance(block, FileBlock):
            (session.workdir / block.name).write_text(block.text, encoding="utf-8")
            continue
        for step in block.steps:
            printed = session.run(step.command).rstrip("\n")
            actual = printed.split("\n") if printed else []
            while actual and not actual[-1].strip():
                actual.pop()
            if not output_matches(actual, step.expected, block.rel):
                problems.append(Problem(step.first_line + 1, f"$ {step.command}\n--- page\n"
                                        + "\n".join(step.expected) + "\n--- printed\n" + "\n".join(actual),
                                        actual, step))
    problems.extend(check_numbers(text, session))
    return problems


def _json_value(document, dotted: str):
    value = document
    for key in dotted.split("."):
        value = value[int(key)] if isinstance(value, list) else value[key]
    return value


def checked_value(spec: str, session: Session):
    """The value a ``<!-- check SPEC -->`` names: a float (JSON key path), or the text to search."""
    spec = spec.strip()
    if spec == "$":
        return "\n".join(session.outputs)
    name, _, key = spec.partition(":")
    path = session.workdir / name
    if not key:
        return path.read_text(encoding="utf-8")
    factor = 1.0
    if "*" in key:
        key, scale = key.split("*", 1)
        factor = float(scale)
    return float(_json_value(json.loads(path.read_text(encoding="utf-8")), key)) * factor


def check_numbers(text: str, session: Session) -> list:
    """Problems of the page's ``<!-- check -->`` numbers (see the module docstring)."""
    problems = []
    for m in CHECK.finditer(text):
        printed, spec = m.group(1), m.group(2)
        line = text.count("\n", 0, m.start()) + 1
        try:
            value = checked_value(spec, session)
        except (OSError, KeyError, IndexError, ValueError) as exc:
            problems.append(Problem(line, f"check {spec}: {type(exc).__name__}: {exc}"))
            continue
        if isinstance(value, str):
            if printed.lstrip("+-") not in {n.lstrip("+-") for n in NUMBER.findall(value)}:
                problems.append(Problem(line, f"{printed} does not appear in {spec}"))
            continue
        decimals = -Decimal(printed).as_tuple().exponent      # 1.3682e-4: 8
        if abs(value - float(printed)) > 10.0 ** -decimals * (1 + 1e-9):
            exponent = "e" in printed.lower()
            problems.append(Problem(line, f"{printed} on the page, {value:.{decimals + 2}f} from {spec}",
                                    [f"{value:.{len(printed.lower().split('e')[0].split('.')[-1])}e}" if exponent
                                     else f"{value:.{decimals}f}"], span=m.span(1)))
    return problems


def update_page(path: Path, workdir: Path) -> list:
    """Rewrite the outputs and checked numbers of a page that differ; returns what could not be rewritten."""
    problems = run_page(path, workdir)
    text = path.read_text(encoding="utf-8")
    left = []
    for p in sorted((p for p in problems if p.span), key=lambda p: -p.span[0]):   # same line count
        text = text[:p.span[0]] + p.actual[0] + text[p.span[1]:]
    lines = text.split("\n")
    for p in sorted((p for p in problems if not p.span), key=lambda p: -p.line):
        if p.step is None or any(e.strip() == "..." for e in p.step.expected):
            left.append(p)
            continue
        start, stop = p.step.output_lines
        lines[start:stop] = p.actual
    path.write_text("\n".join(lines), encoding="utf-8")
    return left


def main(argv=None) -> int:
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("pages", nargs="+", type=Path)
    parser.add_argument("--update", action="store_true", help="rewrite the outputs that differ")
    parser.add_argument("--workdir", type=Path, help="run in this (new, empty) directory and keep it")
    args = parser.parse_args(argv)
    bad = 0
    for page in args.pages:
        with tempfile.TemporaryDirectory() as tmp:
            where = Path(tmp)
            if args.workdir:
                where = args.workdir / page.stem
                where.mkdir(parents=True)
            found = update_page(page, where) if args.update else run_page(page, where)
        for p in found:
            print(f"{page}:{p.line}: {p.why}\n")
        bad += len(found)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
