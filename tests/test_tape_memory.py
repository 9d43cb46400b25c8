"""Bounded memory on long tapes (issue 16, item 7): the block reader and ``track FILE`` fed block by block.

References: the reader's peak (tracemalloc) against the size of the arrays it returns (68 bytes a row: int64,
float64, '<U9', float64, float64); the line-by-line reference parser (:class:`TapeStream`), which reads one line
at a time, for the rows and the errors a reader split into tiny blocks must give; the solution of ``track`` on
the same tape read as one block (the whole tape pushed at once, as before the block reader).
"""
from __future__ import annotations

import dataclasses
import io
import json
import tracemalloc

import numpy as np
import pytest

import spintrack.filters.io.tape_reader as tape_reader
from spintrack.filters.io.tape import Tape, format_tape, write_tape
from spintrack.filters.io.tape_reader import TapeBlocks, TapeStream, read_tape
from spintrack.models.errors import InputError

EPOCH = "1968-09-25T02:55:26.000000Z"


def _random_tape(n: int, seed: int = 1) -> Tape:
    rng = np.random.default_rng(seed)
    kind = np.where(rng.random(n) < 0.02, "sun", "pulse")
    width = rng.uniform(1e-4, 3e-4, n)
    width[kind == "sun"] = np.nan
    return Tape(epoch=EPOCH, metadata={"format": "spintrack-tape/1", "epoch": EPOCH},
                set_id=np.repeat(np.arange(1, 101), n // 100), t=np.sort(rng.uniform(0, 1500, n)),
                kind=kind, width=width, amplitude=np.full(n, np.nan))


def test_reader_peak_memory_is_a_small_multiple_of_the_arrays(tmp_path):
    """200,000 rows: the peak of Python allocations while reading stays under 3 times the arrays returned
    (the whole-file parse of before held every field as a Python string: about 10 times)."""
    n = 200_000
    tape = _random_tape(n)
    path = tmp_path / "long.csv"
    write_tape(path, tape)
    tracemalloc.start()
    try:
        back = read_tape(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert back.identical(tape)
    final = sum(getattr(back, c).nbytes for c in ("set_id", "t", "kind", "width", "amplitude"))
    assert final == 68 * n
    assert peak < 3 * final, (peak / n, final / n)


@pytest.mark.parametrize("chunk", [1, 7, 64, 1000])
def test_tiny_blocks_give_the_reference_rows(tmp_path, monkeypatch, chunk):
    """A tape read in blocks of ``chunk`` bytes (lines cut anywhere, sets across blocks, CRLF, a blank line,
    spaces: fast and reference blocks mixed) is the reference parser's tape, bit for bit."""
    tape = _random_tape(300, seed=chunk)
    lines = format_tape(tape).splitlines(keepends=True)
    lines[40] = lines[40].replace(",", " , ", 1)          # spaces: a reference block
    lines[90] = lines[90].replace("\n", "\r\n")
    lines.insert(150, "\n")                               # a blank line
    data = "".join(lines).encode()
    path = tmp_path / "t.csv"
    path.write_bytes(data)
    monkeypatch.setattr(tape_reader, "CHUNK_BYTES", chunk)
    got = read_tape(path)
    ref = TapeStream(io.BytesIO(data), str(path)).read_all()
    assert got.identical(ref) and len(got) == 300
    pieces = list(TapeBlocks(path, chunk_bytes=chunk))
    assert sum(map(len, pieces)) == 300 and all(len(p) for p in pieces)


@pytest.mark.parametrize("chunk", [1, 50, 4096, 1 << 20])
@pytest.mark.parametrize("bad, reason", [
    (lambda lines: lines.__setitem__(250, lines[250].replace("pulse", "pulsar")), "unknown kind 'pulsar'"),
    (lambda lines: lines.__setitem__(250, "1,0.5,pulse,0.0002,\n"), "t goes backwards: 0.5 after"),
    (lambda lines: lines.__setitem__(250, lines[250][:-1] + ",\n"), "expected 5 fields"),
])
def test_an_error_in_a_later_block_names_its_line(tmp_path, chunk, bad, reason):
    """The error of a bad row far into the file is the reference parser's: the same line and reason, whatever the
    block size (the order of t is checked across blocks)."""
    tape = _random_tape(300, seed=3)
    lines = format_tape(tape).splitlines(keepends=True)
    bad(lines)
    data = "".join(lines).encode()
    path = tmp_path / "t.csv"
    path.write_bytes(data)
    with pytest.raises(InputError) as ref:
        TapeStream(io.BytesIO(data), str(path)).read_all()
    with pytest.raises(InputError) as got:
        list(TapeBlocks(path, chunk_bytes=chunk))
    assert str(got.value) == str(ref.value)
    assert got.value.line == 251 and reason in got.value.reason


def test_a_bad_utf8_byte_in_a_later_block(tmp_path):
    tape = _random_tape(300, seed=4)
    data = bytearray(format_tape(tape).encode())
    at = data.index(b"pulse", len(data) // 2)
    data[at + 1] = 0xFF
    path = tmp_path / "t.csv"
    path.write_bytes(bytes(data))
    with pytest.raises(InputError) as ref:
        TapeStream(io.BytesIO(bytes(data)), str(path)).read_all()
    with pytest.raises(InputError) as got:
        list(TapeBlocks(path, chunk_bytes=256))
    assert str(got.value) == str(ref.value) and "not UTF-8" in str(got.value)


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.simulation import simulation_to_tape, truth_document, write_json
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    sim = simulate(scenario, 1602)
    d = tmp_path_factory.mktemp("blocks")
    write_tape(d / "tape.csv", simulation_to_tape(scenario, sim))
    write_json(d / "truth.json", truth_document(sim))
    return d


def test_track_file_in_blocks_is_the_whole_tape_solution(two_sets, monkeypatch):
    """``track FILE`` read in blocks of 4 kB (each data set split across tens of blocks) writes the same solution
    as the tape read as one block, to the last bit."""
    from spintrack.filters.cli.command import main

    d = two_sets
    common = ["track", str(d / "tape.csv"), "--config", "ats3-scns", "--free",
              "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg",
              "--truth", str(d / "truth.json"), "--labels-from-truth"]
    monkeypatch.setattr(tape_reader, "CHUNK_BYTES", 1 << 30)
    assert main(common + ["--out", str(d / "whole.json")]) == 0
    monkeypatch.setattr(tape_reader, "CHUNK_BYTES", 4096)
    assert main(common + ["--out", str(d / "blocks.json")]) == 0
    whole, blocks = (json.loads((d / n).read_text()) for n in ("whole.json", "blocks.json"))
    assert whole["n_used"] > 1000
    assert whole == blocks
