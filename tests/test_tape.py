"""Tapes: spintrack-tape/1 CSV and the legacy SCAT tape (formats.md section 2).

References: round trips are checked bit for bit against the tape that was
written; the bad inputs under tests/data/bad_tapes/ have their offending line
counted by hand; the SCAT layout is checked against records composed by hand
from the Fortran formats of seed 001 (end of Chapter 3 section I.B).
"""
from __future__ import annotations

import io
import math
import os
import random
import threading
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spintrack.models.errors import InputError
from spintrack.filters.io.scat_tape import read_scat_tape, write_scat_tape
from spintrack.filters.io.tape import KINDS, TAPE_FORMAT, Tape, TapeRow, format_epoch, format_tape, parse_epoch, write_tape
from spintrack.filters.io.tape_reader import TapeStream, iter_tape, read_tape

BAD = Path(__file__).parent / "data" / "bad_tapes"
EPOCH = "1968-09-25T02:55:26.000000Z"
HEADER = f"# format: {TAPE_FORMAT}\n# epoch: {EPOCH}\n"
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("tapes")


def write_bytes(directory: Path, data: bytes, name: str = "x.csv") -> Path:
    path = directory / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------
# Strategies
# ---------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
maybe_empty = st.one_of(st.just(math.nan), finite)
utc_times = st.datetimes(min_value=datetime(1, 1, 1), max_value=datetime(9999, 12, 31, 23, 59, 59),
                         timezones=st.just(timezone.utc))
meta_text = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\n\r"), max_size=12
).map(str.strip)
meta_keys = meta_text.filter(lambda k: k and ":" not in k and k not in ("format", "epoch"))


@st.composite
def tapes(draw, max_rows=40):
    n = draw(st.integers(0, max_rows))
    epoch = format_epoch(draw(utc_times))
    extra = draw(st.dictionaries(meta_keys, meta_text, max_size=3))
    metadata = {"format": TAPE_FORMAT, "epoch": epoch, **extra}
    return Tape(
        epoch=epoch,
        metadata=metadata,
        set_id=draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=n, max_size=n)),
        t=sorted(draw(st.lists(finite, min_size=n, max_size=n))),
        kind=draw(st.lists(st.sampled_from(KINDS), min_size=n, max_size=n)),
        width=draw(st.lists(maybe_empty, min_size=n, max_size=n)),
        amplitude=draw(st.lists(maybe_empty, min_size=n, max_size=n)),
    )


def outcome(read):
    """('ok', Tape) or ('error', message); anything else propagates and fails the test."""
    try:
        return "ok", read()
    except InputError as exc:
        assert exc.line is None or exc.line >= 1, f"line {exc.line} in {exc}"
        return "error", str(exc)


def check_reader_on(directory: Path, data: bytes):
    """read_tape and the streaming reader agree on ``data``; a read tape is well formed."""
    path = write_bytes(directory, data)
    whole = outcome(lambda: read_tape(path))
    streamed = outcome(lambda: TapeStream(io.BytesIO(data), str(path)).read_all())
    assert whole[0] == streamed[0], f"read_tape {whole} vs stream {streamed}"
    if whole[0] == "error":
        assert whole[1] == streamed[1]
        assert whole[1].startswith(str(path)), whole[1]
        return
    tape, other = whole[1], streamed[1]
    assert tape.identical(other)
    assert np.isfinite(tape.t).all()
    assert not (np.diff(tape.t) < 0).any()
    assert set(tape.kind.tolist()) <= set(KINDS)
    assert not np.isinf(tape.width).any() and not np.isinf(tape.amplitude).any()
    assert tape.set_id.dtype == np.int64 and tape.kind.dtype == np.dtype("<U9")


# ---------------------------------------------------------------------------
# Round trip and garbage
# ---------------------------------------------------------------------------


@SETTINGS
@given(tape=tapes())
def test_write_then_read_is_identity(scratch, tape):
    path = scratch / "roundtrip.csv"
    write_tape(path, tape)
    back = read_tape(path)
    assert back.identical(tape), (format_tape(tape), format_tape(back))
    with open(path, encoding="utf-8", newline="") as handle:
        assert iter_tape(handle, str(path)).read_all().identical(tape)


@SETTINGS
@given(data=st.one_of(st.binary(max_size=400), st.binary(max_size=300).map(lambda b: HEADER.encode() + b)))
def test_random_bytes_raise_only_input_error(scratch, data):
    check_reader_on(scratch, data)


TOKENS = ["1", "0", "-", "+", ".", "e", "E", "5", "12", "0.5", ",", ",", "\n", "\n", "\r\n", " ", "\t",
          "#", ":", "# format: spintrack-tape/1", "# epoch: 1968-09-25T02:55:26Z", "set", "t", "kind",
          "width", "amplitude", "pulse", "sun", "earth_in", "earth_out", "nan", "inf", "1e999", "\ufeff",
          "\xe9", "99999999999999999999", "1_0"]


@SETTINGS
@given(tokens=st.lists(st.sampled_from(TOKENS), max_size=80))
def test_random_token_soup_raises_only_input_error(scratch, tokens):
    check_reader_on(scratch, ("".join(tokens)).encode("utf-8"))


def _mutate(text: str, rnd: random.Random, n_ops: int) -> str:
    lines = text.rstrip("\n").split("\n")
    for _ in range(n_ops):
        op = rnd.randrange(6)
        i = rnd.randrange(len(lines))
        line = lines[i]
        if op == 0 and line:                       # delete a character
            j = rnd.randrange(len(line))
            lines[i] = line[:j] + line[j + 1:]
        elif op == 1:                              # insert a character
            j = rnd.randrange(len(line) + 1)
            lines[i] = line[:j] + rnd.choice(",.-+e 0123456789#:\r\tnaNifx\x00") + line[j:]
        elif op == 2:                              # duplicate a line
            lines.insert(i, line)
        elif op == 3 and len(lines) > 1:           # delete a line
            del lines[i]
        elif op == 4:                              # swap two lines
            k = rnd.randrange(len(lines))
            lines[i], lines[k] = lines[k], lines[i]
        else:                                      # replace a field
            fields = line.split(",")
            fields[rnd.randrange(len(fields))] = rnd.choice(["", "nan", "-inf", "1e400", "x", " 1 ", "moon", "7"])
            lines[i] = ",".join(fields)
    return "\n".join(lines) + rnd.choice(["", "\n", "\r\n"])


def _with_unknown_first_column(text: str, rnd: random.Random) -> str:
    """Prefix an ignored column, whose values may look like anything (even '#...')."""
    out, in_body = [], False
    for line in text.split("\n"):
        if in_body and line:
            line = rnd.choice(["x", "#x", "", " ", "nan"]) + "," + line
        elif not in_body and not line.startswith("#"):
            line, in_body = "source," + line, True
        out.append(line)
    return "\n".join(out)


@SETTINGS
@given(tape=tapes(max_rows=8), seed=st.integers(0, 2**32 - 1), n_ops=st.integers(0, 4),
       extra_column=st.booleans())
def test_mutated_tapes_raise_only_input_error(scratch, tape, seed, n_ops, extra_column):
    rnd = random.Random(seed)
    text = format_tape(tape)
    if extra_column:
        text = _with_unknown_first_column(text, rnd)
    text = _mutate(text, rnd, n_ops)
    check_reader_on(scratch, text.encode("utf-8", "surrogatepass"))


# ---------------------------------------------------------------------------
# Bad inputs, one per rule (line numbers counted by hand in the files)
# ---------------------------------------------------------------------------

BAD_CASES = [
    ("missing_format.csv", 3, "missing '# format"),
    ("missing_epoch.csv", 3, "missing '# epoch"),
    ("wrong_format.csv", 1, "unsupported format 'spintrack-tape/9'"),
    ("bad_epoch.csv", 3, "bad epoch"),
    ("missing_column.csv", 4, "missing required column 'kind'"),
    ("unparsable_value.csv", 5, "width: '0.0002x1' is not a decimal number"),
    ("nan_value.csv", 6, "t: 'NaN' is not finite"),
    ("inf_value.csv", 5, "amplitude: 'inf' is not finite"),
    ("t_backwards.csv", 7, "t goes backwards: 0.098764 after 0.098765 (line 5)"),
    ("unknown_kind.csv", 5, "unknown kind 'star'"),
    ("wrong_field_count.csv", 5, "expected 5 fields"),
    ("empty.csv", 1, "empty file"),
]


@pytest.mark.parametrize("name, line, reason", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_tape_names_file_line_and_reason(name, line, reason):
    path = BAD / name
    with pytest.raises(InputError) as info:
        read_tape(path)
    err = info.value
    assert (err.path, err.line) == (str(path), line), str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith(f"{path}:{line}: "), str(err)
    # The streaming reader refuses the same file at the same place.
    with open(path, "rb") as handle, pytest.raises(InputError) as streamed:
        list(iter_tape(handle, str(path)))
    assert str(streamed.value) == str(err)


@pytest.mark.parametrize(
    "text, line, reason",
    [
        (HEADER + "set,t,kind\n1,1e999,sun\n", 4, "overflows float64"),
        (HEADER + "set,t,kind\n1,0.5,sun\n1,0.5,sun\n1,0.4999,sun\n", 6, "t goes backwards"),
        (HEADER + "note,set,t,kind\nx,1,0.5,sun\n#x,1,0.6,sun\n", 5, "'#' line after the column line"),
        (HEADER + "set,t,kind\n1.5,0.1,sun\n", 4, "set: '1.5' is not an integer"),
        (HEADER + "set,t,kind\n99999999999999999999,0.1,sun\n", 4, "out of the int64 range"),
        (HEADER + "set,t,kind\n1,,sun\n", 4, "t: empty"),
        (HEADER + "set,t,kind\n1,1_0,sun\n", 4, "not a decimal number"),
        (HEADER + "set,t,kind\n1,0.1,sun\n# late: key\n", 5, "'#' line after the column line"),
        (HEADER + "# epoch: 1968-09-25T02:55:27Z\nset,t,kind\n", 3, "given twice"),
        (HEADER + "# just a comment\nset,t,kind\n", 3, "is not '# key: value'"),
        (HEADER + "set,t,kind,t\n", 3, "column 't' named twice"),
        (HEADER + "# spacecraft: ATS-3\n", 3, "end of file before the column line"),
        (HEADER + "set,t,kind\n1,0.1,sun\n".replace("0.1", "0.1\xff"), 4, "cannot read: not UTF-8 text (byte 0xFF at column 6)"),
    ],
)
def test_more_bad_inputs(scratch, text, line, reason):
    data = text.encode("utf-8") if "\xff" not in text else text.encode("latin-1")
    path = write_bytes(scratch, data, "bad.csv")
    with pytest.raises(InputError) as info:
        read_tape(path)
    assert info.value.line == line and reason in info.value.reason, str(info.value)


def test_epoch_parsing_is_strict():
    assert parse_epoch("1968-09-25T02:55:26Z") == datetime(1968, 9, 25, 2, 55, 26, tzinfo=timezone.utc)
    assert parse_epoch("1968-09-25T02:55:26.000001+00:00").microsecond == 1
    assert parse_epoch("1968-09-25T02:55:26.5Z").microsecond == 500000
    for bad in ["1968-09-25T02:55:26", "1968-09-25 02:55:26Z", "1968-09-25T02:55:26.0000001Z",
                "1968-09-25T02:55:26+01:00", "1968-02-30T00:00:00Z", "1968-09-25T24:00:00Z",
                "68-09-25T02:55:26Z", "1968-09-25T02:55:26z", " 1968-09-25T02:55:26Z"]:
        with pytest.raises(ValueError):
            parse_epoch(bad)


# ---------------------------------------------------------------------------
# Good inputs that are not in the writer's canonical form
# ---------------------------------------------------------------------------


def test_columns_any_order_unknown_ignored_optional_absent(scratch):
    text = ("\ufeff# epoch: 1968-09-25T02:55:26Z\r\n# format: spintrack-tape/1\r\n# note: a: b\r\n\r\n"
            "kind,source,t,set\r\n pulse ,HIP 1, 0.25 ,7\r\nsun,,5e-1,7\r\n\r\nearth_in,x,0.5,8\r\n")
    tape = read_tape(write_bytes(scratch, text.encode("utf-8")))
    assert tape.epoch == "1968-09-25T02:55:26Z"
    assert list(tape.metadata.items()) == [("epoch", "1968-09-25T02:55:26Z"),
                                           ("format", TAPE_FORMAT), ("note", "a: b")]
    assert tape.set_id.tolist() == [7, 7, 8]
    assert tape.t.tolist() == [0.25, 0.5, 0.5]
    assert tape.kind.tolist() == ["pulse", "sun", "earth_in"]
    assert np.isnan(tape.width).all() and np.isnan(tape.amplitude).all()


def test_spec_example_reads_as_printed(scratch):
    text = (HEADER + "# spacecraft: ATS-3\n# sensor: slit-scanner\nset,t,kind,width,amplitude\n"
            "1,0.012345,pulse,0.000211,\n1,0.098765,sun,,\n")
    tape = read_tape(write_bytes(scratch, text.encode()))
    assert len(tape) == 2 and tape.epoch == EPOCH
    assert tape.metadata["spacecraft"] == "ATS-3" and tape.metadata["sensor"] == "slit-scanner"
    assert tape.t.tolist() == [0.012345, 0.098765]
    assert tape.width[0] == 0.000211 and np.isnan(tape.width[1])
    assert tape.select(tape.kind == "sun").t.tolist() == [0.098765]


def test_writer_refuses_bad_tape_and_writes_nothing(scratch):
    path = scratch / "refused.csv"
    good = dict(epoch=EPOCH, metadata={}, set_id=[1, 1], kind=["pulse", "sun"],
                width=[1e-4, math.nan], amplitude=[math.nan, math.nan])
    for bad in [dict(good, t=[0.2, 0.1]), dict(good, t=[0.1, math.nan]),
                dict(good, t=[0.1, 0.2], kind=["pulse", "moon"]),
                dict(good, t=[0.1, 0.2], epoch="1968-09-25"),
                dict(good, t=[0.1, 0.2], metadata={"a:b": "c"})]:
        with pytest.raises(ValueError):
            write_tape(path, Tape(**bad))
        assert not path.exists()
    assert not [f for f in os.listdir(scratch) if "refused" in f]
    with pytest.raises(ValueError):  # '<U9' would silently cut this to 'earth_out'
        Tape(**dict(good, t=[0.1, 0.2], kind=["pulse", "earth_outside"]))


def test_microsecond_times_far_from_epoch_survive(scratch):
    # A day of data at 1 us resolution: repr keeps every digit (86399.999999 needs 11).
    t_us = np.array([0, 1, 43_200_000_001, 86_399_999_999], dtype=np.int64)
    tape = Tape(EPOCH, {}, [1, 1, 2, 3], t_us / 1e6, ["sun"] * 4, [math.nan] * 4, [math.nan] * 4)
    path = scratch / "us.csv"
    write_tape(path, tape)
    back = read_tape(path)
    assert np.array_equal(np.rint(back.t * 1e6).astype(np.int64), t_us)


# ---------------------------------------------------------------------------
# Streaming
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True])
def test_stream_yields_rows_before_the_writer_finishes(binary):
    read_fd, write_fd = os.pipe()
    first_row_seen = threading.Event()
    writer_done = threading.Event()
    waited = {}

    def writer():
        with os.fdopen(write_fd, "wb", buffering=0) as out:
            out.write((HEADER + "set,t,kind,width,amplitude\n1,0.012345,pulse,0.000211,\n").encode())
            waited["first"] = first_row_seen.wait(timeout=5.0)
            for k in range(3):
                time.sleep(0.01)
                out.write(f"1,{0.1 + k},sun,,\n".encode())
        writer_done.set()

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    with os.fdopen(read_fd, "rb" if binary else "r", **({} if binary else {"encoding": "utf-8"})) as src:
        stream = iter_tape(src, "<pipe>")
        assert stream.metadata == {"format": TAPE_FORMAT, "epoch": EPOCH}
        rows = iter(stream)
        first = next(rows)
        done_at_first = writer_done.is_set()
        first_row_seen.set()
        rest = list(rows)
    thread.join(timeout=10)
    assert not done_at_first, "the first row came only after the writer had finished"
    assert waited["first"], "the writer waited 5 s without the reader yielding the first row"
    assert isinstance(first, TapeRow) and math.isnan(first.amplitude)
    assert (first.set_id, first.t, first.kind, first.width, first.line) == (1, 0.012345, "pulse", 0.000211, 4)
    assert [(r.t, r.kind, r.line) for r in rest] == [(0.1, "sun", 5), (1.1, "sun", 6), (2.1, "sun", 7)]


def test_stream_yields_good_rows_then_raises_at_bad_line():
    text = HEADER + "set,t,kind\n1,0.1,sun\n1,0.2,sun\n1,0.15,sun\n"
    stream = iter_tape(io.StringIO(text), "in.csv")
    got = []
    with pytest.raises(InputError) as info:
        for row in stream:
            got.append(row.t)
    assert got == [0.1, 0.2]
    assert (info.value.path, info.value.line) == ("in.csv", 6)


def test_stream_header_errors_raise_before_any_row():
    with pytest.raises(InputError) as info:
        iter_tape(io.StringIO("set,t,kind\n1,0.1,sun\n"), "in.csv")
    assert info.value.line == 1 and "format" in info.value.reason


# ---------------------------------------------------------------------------
# Legacy SCAT tape
# ---------------------------------------------------------------------------


def test_scat_layout_matches_the_fortran_formats(scratch):
    # Set 3 of 9 transits starting 02:55:26.000000: the header is (6X,I3,I6,2I5,F12.6),
    # the transits 8(F10.6,I5) -- eight in the first record, one in the second.
    dts_us = [12345, 98765, 511000, 523001, 1077000, 1088500, 1642000, 1653000, 13990001]
    widths = [211, -100, 190, 200, 215, 180, 205, 0, 99]
    kind = ["sun" if w == -100 else "pulse" for w in widths]
    width = [math.nan if w == -100 else w / 1e6 for w in widths]
    tape = Tape(EPOCH, {}, [3] * 9, np.array(dts_us) / 1e6, kind, width, [math.nan] * 9)
    path = scratch / "layout.scat"
    write_scat_tape(path, tape)
    expected = (
        "      " "  3" "     9" "    2" "   55" "   26.000000" "\n"
        "  0.012345" "  211" "  0.098765" " -100" "  0.511000" "  190" "  0.523001" "  200"
        "  1.077000" "  215" "  1.088500" "  180" "  1.642000" "  205" "  1.653000" "    0" "\n"
        " 13.990001" "   99" "\n"
    )
    assert path.read_text() == expected
    back = read_scat_tape(path, "1968-09-25")
    tape.metadata = {"format": TAPE_FORMAT, "epoch": EPOCH}  # what the SCAT reader gives back
    assert back.identical(tape)


def test_scat_reader_hand_written_tape_with_fortran_implied_decimal(scratch):
    # Second set starts 10.5 s after the first; "   1500000" in F10.6 is 1.5 s (implied decimal).
    text = (
        "      " "  1" "     2" "   14" "    7" "    5.250000" "\n"
        "  0.000000" " -100" "   1500000" "  250" "\n"
        "XXXXXX" "  2" "     1" "   14" "    7" "   15.75" "\n"
        "  0.000100" "  300" "\n"
        "\n"
    )
    path = write_bytes(scratch, text.encode(), "hand.scat")
    tape = read_scat_tape(path, "1968-03-13")
    assert tape.epoch == "1968-03-13T14:07:05.250000Z"
    assert tape.set_id.tolist() == [1, 1, 2]
    assert tape.t.tolist() == [0.0, 1.5, 10.5001]
    assert tape.kind.tolist() == ["sun", "pulse", "pulse"]
    assert np.isnan(tape.width[0]) and tape.width[1:].tolist() == [250e-6, 300e-6]
    assert np.isnan(tape.amplitude).all()


def test_scat_data_set_crossing_midnight(scratch):
    # Set 1 starts 23:59:50 on 25 Sep and runs past midnight; set 2 starts 00:00:20 on 26 Sep.
    start = datetime(1968, 9, 25, 23, 59, 50, tzinfo=timezone.utc)
    absolute = [start + timedelta(seconds=s) for s in (0.5, 9.999999, 10.000001, 14.0)]
    absolute += [datetime(1968, 9, 26, 0, 0, 20, 250000, tzinfo=timezone.utc),
                 datetime(1968, 9, 26, 0, 0, 21, tzinfo=timezone.utc)]
    t = np.array([(a - start) / timedelta(microseconds=1) for a in absolute]) / 1e6
    tape = Tape(format_epoch(start), {}, [1, 1, 1, 1, 2, 2], t,
                ["pulse", "sun", "pulse", "pulse", "sun", "pulse"],
                [2e-4, math.nan, 1.9e-4, 2.1e-4, math.nan, 2e-4], [math.nan] * 6)
    path = scratch / "midnight.scat"
    write_scat_tape(path, tape)
    lines = path.read_text().splitlines()
    assert lines[0] == "      " "  1" "     4" "   23" "   59" "   50.000000"
    assert lines[2] == "      " "  2" "     2" "    0" "    0" "   20.250000"
    back = read_scat_tape(path, "1968-09-25")
    assert back.epoch == "1968-09-25T23:59:50.000000Z"
    assert back.t.tolist() == t.tolist(), (back.t, t)
    assert back.kind.tolist() == tape.kind.tolist()


@st.composite
def scat_tapes(draw):
    epoch_dt = draw(st.datetimes(min_value=datetime(1960, 1, 1), max_value=datetime(1999, 12, 31),
                                 timezones=st.just(timezone.utc)))
    t_us, sets, widths = [], [], []
    now = draw(st.integers(0, 60_000_000))  # the first set starts at the epoch
    for k, set_no in enumerate(sorted(draw(st.sets(st.integers(-99, 999), min_size=1, max_size=5)))):
        if k:
            now += draw(st.integers(0, 8 * 3600 * 1_000_000))  # next set: up to 8 h later
        for step in draw(st.lists(st.integers(0, 60_000_000), min_size=1, max_size=14)):
            t_us.append(now)
            sets.append(set_no)
            widths.append(draw(st.one_of(st.just(-100), st.integers(0, 99999))))
            now += step
    epoch = format_epoch(epoch_dt)
    w = np.array(widths)
    return Tape(epoch, {"format": TAPE_FORMAT, "epoch": epoch}, sets, np.array(t_us) / 1e6,
                np.where(w == -100, "sun", "pulse"), np.where(w == -100, np.nan, w / 1e6),
                np.full(len(w), np.nan))


@SETTINGS
@given(tape=scat_tapes())
def test_scat_round_trip_is_identity(scratch, tape):
    path = scratch / "rt.scat"
    write_scat_tape(path, tape)
    back = read_scat_tape(path, tape.epoch[:10])
    assert back.identical(tape), (path.read_text(), back.t, tape.t)


@pytest.mark.parametrize(
    "text, line, reason",
    [
        ("      " "  1" "     9" "    2" "   55" "   26.000000" "\n" + "  0.012345  211" * 8 + "\n", 1,
         "end of file inside set 1: header promises 9 transits, found 8"),
        ("      " "  1" "     1" "    2" "   55" "   26.000000" "\n" "  0.012345   -5\n", 2, "negative width -5"),
        ("      " "  1" "     1" "   25" "   55" "   26.000000" "\n" "  0.012345  211\n", 1, "not a time of day"),
        ("      " "  1" "     1" "    2" "   55" "   26.000000" " 7\n" "  0.012345  211\n", 1, "after column 37"),
        ("      " "  1" "     1" "    2" "   55" "   26.000000" "\n" "  0.01a345  211\n", 2, "transit time"),
        ("      " "  1" "     1" "    2" "   55" "   26.000000" "\n" "  0.012345  211  0.1  2\n", 2, "text after the 1"),
        ("      " "  1" "     2" "    2" "   55" "   26.000000" "\n" "  0.012345  211  0.012344  200\n", 2,
         "goes backwards"),
        ("      " "  1" "     1" "    2" "   55" "   26.000000" "\n" " 0.0123451  211\n", 2, "finer than a microsecond"),
        ("", 1, "empty SCAT tape"),
    ],
)
def test_scat_bad_inputs(scratch, text, line, reason):
    path = write_bytes(scratch, text.encode(), "bad.scat")
    with pytest.raises(InputError) as info:
        read_scat_tape(path, "1968-09-25")
    assert (info.value.path, info.value.line) == (str(path), line) and reason in info.value.reason, str(info.value)


def test_scat_first_set_far_from_epoch_keeps_absolute_times(scratch):
    # 2000 s after the epoch does not fit F10.6, so the first set starts at its first transit.
    tape = Tape(EPOCH, {}, [1, 1], [2000.25, 2001.0], ["sun", "pulse"], [math.nan, 2e-4], [math.nan] * 2)
    path = scratch / "late.scat"
    write_scat_tape(path, tape)
    assert path.read_text().splitlines()[0] == "      " "  1" "     2" "    3" "   28" "   46.250000"
    back = read_scat_tape(path, "1968-09-25")
    assert back.epoch == "1968-09-25T03:28:46.250000Z"  # 02:55:26 + 2000.25 s
    assert back.t.tolist() == [0.0, 0.75]


def test_scat_writer_refuses_what_it_cannot_hold(scratch):
    path = scratch / "refused.scat"
    base = dict(epoch=EPOCH, metadata={}, set_id=[1, 1], t=[0.1, 0.2], amplitude=[math.nan] * 2)
    for bad in [dict(base, kind=["pulse", "earth_in"], width=[1e-4, math.nan]),
                dict(base, kind=["pulse", "pulse"], width=[1e-4, math.nan]),
                dict(base, kind=["pulse", "pulse"], width=[1e-4, 0.2]),
                dict(base, set_id=[1, 2], t=[0.1, 90000.0], kind=["sun", "sun"], width=[math.nan] * 2),
                dict(base, t=[-0.1, 0.2], kind=["sun", "sun"], width=[math.nan] * 2)]:
        with pytest.raises(ValueError):
            write_scat_tape(path, Tape(**bad))
        assert not path.exists()
