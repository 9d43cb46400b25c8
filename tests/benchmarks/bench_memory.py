"""Peak memory (RSS) and wall time of ``read_tape``, ``spintrack track`` and ``spintrack solve`` on long tapes
(issue 16, item 7): 0.2 M, 2 M and 8 M rows (a day of data is about 9 M).

The long tapes are made from one simulated pass (``ats3-day269``, 8 data sets, seed 3) repeated: copy ``k`` has
its data sets renumbered ``8 k + 1 ...`` and its times shifted by ``k`` times the pass's span (rounded up to the
next 10 s), so the tape is valid (``t`` never decreases) and every data set is a real one; the copies do not
continue one another's spin phase, so each starts with a re-acquisition. They are cached under build/bench/.

Each command runs in its own process; its peak RSS is that process's ``ru_maxrss`` (``os.wait4``), its wall time
the time to exit. A run still going after ``SPINTRACK_BENCH_MEMORY_TIMEOUT`` seconds (default 900) is killed and
reported with the peak it had reached. ``SPINTRACK_BENCH_MEMORY_ROWS=200000,2000000`` picks the sizes,
``SPINTRACK_BENCH_MEMORY_COMMANDS=read,track`` the commands; ``read-before``, ``track-before`` and
``solve-before`` run the reader and ``track`` of commit 8fa6ec1 (before the block reader; ``git show``, when git
can give it). ``track`` fits the slit angles too (:data:`TRACK_FREE`: with the configuration's free set the
model does not fit a simulated pass and the filter diverges at every re-acquisition).

``python -m tests.benchmarks.bench_memory`` prints the table (rows, command, peak RSS MB, wall s).
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / "build" / "bench"
SIZES = (200_000, 2_000_000, 8_000_000)
COMMANDS = ("read", "track", "solve")
BEFORE_COMMIT = "8fa6ec1"            # main before the block reader


def base_tape() -> Path:
    """The simulated pass the long tapes repeat (cached)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / "base8.csv"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "spintrack.filters.cli", "simulate", "ats3-day269", "--sets", "8",
                        "--seed", "3", "--quiet", "--out", str(path), "--truth", str(CACHE / "base8.json")],
                       check=True, cwd=ROOT)
    return path


def long_tape(n_rows: int) -> Path:
    """A tape of exactly ``n_rows`` rows: the base pass repeated, sets renumbered, times shifted (cached)."""
    from spintrack.filters.io.tape import _header_items
    from spintrack.filters.io.tape_reader import read_tape

    path = CACHE / f"long_{n_rows}.csv"
    if path.exists():
        return path
    base = read_tape(base_tape())
    n_sets = int(base.set_id.max())
    shift = math.ceil((float(base.t.max()) + 1.0) / 10.0) * 10.0
    width = ["" if x != x else repr(x) for x in base.width.tolist()]
    amp = ["" if x != x else repr(x) for x in base.amplitude.tolist()]
    kind = base.kind.tolist()
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        f.writelines(f"# {k}: {v}\n" for k, v in _header_items(base))
        f.write("set,t,kind,width,amplitude\n")
        done, k = 0, 0
        while done < n_rows:
            m = min(len(base), n_rows - done)
            sets = (base.set_id[:m] + k * n_sets).tolist()
            ts = (base.t[:m] + k * shift).tolist()
            f.write("".join(f"{s},{t!r},{c},{w},{a}\n" for s, t, c, w, a in zip(sets, ts, kind, width, amp)))
            done, k = done + m, k + 1
    tmp.replace(path)
    return path


BEFORE_MODULES = (("spintrack.filters.io.tape_reader", "filters/io/tape_reader.py"),
                  ("spintrack.filters.cli.track", "filters/cli/track.py"))


def _before_runner() -> Path | None:
    """A script running the command line with the reader and ``track`` of :data:`BEFORE_COMMIT` (the whole-file
    reader, the whole tape pushed at once) in place of today's, under build/bench (None without git)."""
    out = CACHE / "before" / "run.py"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    for _, rel in BEFORE_MODULES:
        r = subprocess.run(["git", "show", f"{BEFORE_COMMIT}:{rel}"], cwd=ROOT, capture_output=True, text=True)
        if r.returncode:
            return None
        (out.parent / Path(rel).name).write_text(r.stdout)
    out.write_text(
        "import importlib.util, sys\n"
        f"for name, path in {[(m, str(out.parent / Path(rel).name)) for m, rel in BEFORE_MODULES]!r}:\n"
        "    spec = importlib.util.spec_from_file_location(name, path)\n"
        "    mod = importlib.util.module_from_spec(spec)\n"
        "    sys.modules[name] = mod\n"
        "    spec.loader.exec_module(mod)\n"
        "from spintrack.filters.cli.command import main\n"
        "if sys.argv[1] == 'read':\n"
        "    sys.modules['spintrack.filters.io.tape_reader'].read_tape(sys.argv[2])\n"
        "else:\n"
        "    sys.exit(main(sys.argv[1:]))\n")
    return out


TRACK_FREE = "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg"   # the slit angles fitted too


def command(name: str, tape: Path, out: Path) -> list[str] | None:
    """The process of ``name``: ``read``, ``track`` or ``solve``; ``-before`` appended: :data:`BEFORE_COMMIT`'s."""
    py = sys.executable
    base = name.removesuffix("-before")
    if name.endswith("-before"):
        runner = _before_runner()
        if runner is None:
            return None
        cli = [py, str(runner)]
    else:
        cli = [py, "-m", "spintrack.filters.cli"]
    if base == "read":
        return cli + ["read", str(tape)] if name.endswith("-before") else [
            py, "-c", f"from spintrack.filters.io.tape_reader import read_tape; read_tape({str(tape)!r})"]
    if base == "track":
        return cli + ["track", str(tape), "--config", "ats3-scns", "--free", TRACK_FREE, "--out", str(out)]
    if base == "solve":
        return cli + ["solve", str(tape), "--config", "ats3-scns", "--out", str(out), "--quiet"]
    raise ValueError(name)


def measure(cmd: list[str], timeout_s: float) -> dict:
    """Peak RSS (MB) and wall time of one process; killed after ``timeout_s``."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = False
    while True:
        pid, status, usage = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() - t0 > timeout_s:
            p.send_signal(signal.SIGKILL)
            killed = True
            _, status, usage = os.wait4(p.pid, 0)
            break
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode(errors="replace").strip().splitlines()
    p.stderr.close()
    return {"rss_mb": usage.ru_maxrss / 1024.0, "wall_s": wall, "rc": p.returncode, "killed": killed,
            "last": err[-1] if err else ""}


def run(sizes=SIZES, commands=COMMANDS, timeout_s: float = 900.0) -> list[dict]:
    out = []
    for n in sizes:
        tape = long_tape(n)
        for name in commands:
            cmd = command(name, tape, CACHE / f"sol_{name}_{n}.json")
            if cmd is None:
                continue
            r = measure(cmd, timeout_s)
            r.update(rows=n, command=name, load=os.getloadavg()[0])
            print(f"{n:>9} {name:<12} {r['rss_mb']:8.0f} MB {r['wall_s']:8.1f} s rc={r['rc']}"
                  f"{' KILLED' if killed_text(r) else ''} load {r['load']:.1f}  {r['last'][:100]}", flush=True)
            out.append(r)
    return out


def killed_text(r: dict) -> str:
    return f"killed after {r['wall_s']:.0f} s" if r["killed"] else ""


def bench_memory():
    """Rows for run_all: one per size and command."""
    sizes = [int(x) for x in os.environ.get("SPINTRACK_BENCH_MEMORY_ROWS", "").split(",") if x] or SIZES
    commands = [x for x in os.environ.get("SPINTRACK_BENCH_MEMORY_COMMANDS", "").split(",") if x] or COMMANDS
    timeout_s = float(os.environ.get("SPINTRACK_BENCH_MEMORY_TIMEOUT", "900"))
    rows = []
    for r in run(sizes, commands, timeout_s):
        status = killed_text(r) or (f"exit {r['rc']}" if r["rc"] else "")
        rows.append((f"Peak RSS, `{r['command']}` on a {r['rows']:,}-row tape",
                     f"{r['rss_mb']:.0f} MB, {r['wall_s']:.1f} s", f"load {r['load']:.1f} {status}".strip(),
                     "-" if r["command"].endswith("-before") else "< 500 MB at 8 M, flat"))
    return rows


if __name__ == "__main__":
    for row in bench_memory():
        print(" | ".join(row))
