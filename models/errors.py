"""The one error type for bad input.

Every reader (tapes, configurations, scenarios) raises :class:`InputError`
naming the file, the line (or ``None`` when the problem is not on one line)
and the reason. Every reader gets its bytes through :func:`read_input_bytes` (or
:func:`read_input_text`), so that a file that cannot be read is always
``PATH: cannot read: REASON``. The command line turns it into a message on standard error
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


_REASONS = ((FileNotFoundError, "no such file"), (IsADirectoryError, "is a directory"),
            (NotADirectoryError, "a folder on its path is a file"), (PermissionError, "permission denied"))


def read_input_bytes(path) -> bytes:
    """The bytes of the input file ``path``. The one rule for every input (issue 16, item 9): a file
    that cannot be read (missing, a directory, no permission, any other OS error) is an
    :class:`InputError` ``PATH: cannot read: REASON``, never an internal error."""
    from pathlib import Path

    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise cannot_read(path, exc) from None


def cannot_read(path, exc: OSError) -> InputError:
    """The :class:`InputError` ``PATH: cannot read: REASON`` of an ``OSError`` met opening or reading ``path``."""
    reason = next((text for kind, text in _REASONS if isinstance(exc, kind)), None)
    return InputError(path, None, f"cannot read: {reason or (exc.strerror or str(exc)).lower()}")


def decode_utf8(data: bytes, path, *, bom: bool = False) -> str:
    """``data`` as strict UTF-8 text (a leading byte-order mark dropped when ``bom``); an invalid byte
    is an :class:`InputError` ``PATH:LINE: cannot read: not UTF-8 text (byte 0xFF at column C)``."""
    try:
        return data.decode("utf-8-sig" if bom else "utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise InputError(path, line, f"cannot read: not UTF-8 text (byte 0x{data[exc.start]:02X} at column "
                                     f"{column})") from None


def read_input_text(path) -> str:
    """The UTF-8 text of the input file ``path`` (:func:`read_input_bytes`, :func:`decode_utf8`)."""
    return decode_utf8(read_input_bytes(path), path)


MAX_JSON_DEPTH = 200      # nesting of any document spintrack reads (solutions: 32, checked after parsing)


def json_depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in JSON text, brackets inside strings not counted.

    >>> json_depth('{"a": [1, [2, "[[["]]}'), json_depth("[]" * 3), json_depth("3")
    (3, 1, 0)
    """
    import re

    import numpy as np

    bare = re.sub(r'"(?:[^"\\]|\\.)*"', '""', text)
    codes = np.frombuffer(bare.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    step = np.zeros(codes.size, dtype=np.int64)
    step[(codes == ord("[")) | (codes == ord("{"))] = 1
    step[(codes == ord("]")) | (codes == ord("}"))] = -1
    return int(np.cumsum(step).max(initial=0))


def parse_json(text, path="<json>"):
    """The JSON document in ``text`` (str or bytes); every way JSON can fail is an :class:`InputError`
    naming ``path``: a syntax error (with its line), nesting deeper than the parser's recursion limit
    (``RecursionError``: 100 000 ``[``), an integer of more digits than Python converts, bytes that are
    not UTF-8 (:func:`decode_utf8`)."""
    import json

    if isinstance(text, (bytes, bytearray)):
        text = decode_utf8(bytes(text), path)
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:      # before the parser: deep recursion in C can crash the process (3.13)
        raise InputError(path, None, f"not valid JSON: nested too deeply ({depth} levels, at most {MAX_JSON_DEPTH})")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, exc.lineno, f"not valid JSON: {exc.msg}") from None
    except RecursionError:
        raise InputError(path, None, "not valid JSON: nested too deeply") from None
    except ValueError as exc:          # e.g. an integer literal beyond sys.get_int_max_str_digits()
        raise InputError(path, None, f"not valid JSON: {exc}") from None


def read_json(path):
    """The JSON document in ``path``; an unreadable file (:func:`read_input_bytes`) or invalid JSON is
    an :class:`InputError` naming the file (and the line of a syntax error; :func:`parse_json`)."""
    return parse_json(read_input_bytes(path), path)
