#!/usr/bin/env bash
# The wheel works on its own (issue 17): build it, install it in a fresh virtual environment
# outside the checkout (dependencies from the package index), and run the commands from a
# directory outside the checkout. Run by .ci/run after the tests, and by `make wheel-check`.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
started=$SECONDS
WORK=$(mktemp -d "${TMPDIR:-/tmp}/spintrack-wheel.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
case "$WORK/" in "$ROOT"/*) echo "wheel_check: $WORK is inside the checkout" >&2; exit 1 ;; esac
fail() { echo "wheel_check: FAILED: $*" >&2; exit 1; }
step() { echo "wheel_check: $* ($((SECONDS - started)) s)"; }

# Built from a copy of the tracked files (as they are in the work tree), so that a stale
# build/lib of the checkout cannot slip old files into the wheel.
step "building the wheel"
if git rev-parse --git-dir > /dev/null 2>&1; then
    mkdir "$WORK/src"
    git ls-files -z | tar --null -T - -cf - | tar -xf - -C "$WORK/src"
    git ls-files data > "$WORK/data.expected"
    src=$WORK/src
else
    find data -type f ! -path '*/__pycache__/*' > "$WORK/data.expected"
    src=$ROOT
fi
"$PY" -m pip wheel --quiet --no-deps -w "$WORK/dist" "$src" > "$WORK/build.log" 2>&1 || { cat "$WORK/build.log" >&2; fail "pip wheel"; }
wheel=$(ls "$WORK"/dist/spintrack-*.whl)

# every bundled data file is in the wheel, under spintrack/data/
sed 's|^data/|spintrack/data/|' "$WORK/data.expected" | sort > "$WORK/data.want"
"$PY" -c 'import sys, zipfile; print("\n".join(n for n in zipfile.ZipFile(sys.argv[1]).namelist() if n.startswith("spintrack/data/")))' \
    "$wheel" | sort > "$WORK/data.got"
diff "$WORK/data.want" "$WORK/data.got" || fail "the wheel's spintrack/data/ differs from data/ (< missing, > extra)"

step "installing $(basename "$wheel") in a fresh virtual environment"
"$PY" -m venv "$WORK/venv"
VPY=$WORK/venv/bin/python
ST=$WORK/venv/bin/spintrack
"$VPY" -m pip install --quiet "$wheel" > "$WORK/install.log" 2>&1 || { cat "$WORK/install.log" >&2; fail "pip install"; }

mkdir "$WORK/run"
cd "$WORK/run"
unset PYTHONPATH SPINTRACK_DATA
export SPINTRACK_CACHE=$WORK/cache

version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$ROOT/pyproject.toml")
[ "$("$ST" --version)" = "spintrack $version" ] || fail "spintrack --version printed '$("$ST" --version)', not 'spintrack $version'"
"$VPY" -c "import spintrack, spintrack.filters, spintrack.models, spintrack.data" || fail "import spintrack"
if "$VPY" -c "import filters" 2> /dev/null; then fail "'import filters' works: the wheel must install spintrack only"; fi
if "$VPY" -c "import models" 2> /dev/null; then fail "'import models' works: the wheel must install spintrack only"; fi
data=$("$VPY" -c "from spintrack.models.paths import data_dir; print(data_dir())")
case "$data/" in "$WORK/venv/"*) ;; *) fail "data_dir() is $data, not inside the installed package" ;; esac

"$ST" scenarios > scenarios.txt
for toml in "$ROOT"/data/scenarios/*.toml; do
    grep -q "^$(basename "$toml" .toml) " scenarios.txt || fail "spintrack scenarios does not list $(basename "$toml" .toml)"
done

free=xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg
step "simulate, identify, solve, track, report from $PWD"
"$ST" simulate ats3-day269 --seed 1 --sets 2 --quiet --out t.csv --truth truth.json
"$ST" identify t.csv --config ats3-scns --out ids.csv
"$ST" solve t.csv --config ats3-scns --labels ids.csv --free "$free" --out sol.json
"$ST" track t.csv --config ats3-scns --filter ekf --free "$free" --truth truth.json --out track.json
"$ST" report sol.json --tape t.csv --plots plots        # the configuration named in the tape's metadata
for f in t.csv truth.json ids.csv sol.json track.json; do [ -s "$f" ] || fail "$f not written"; done
ls plots/*.png > /dev/null || fail "report wrote no plots"
rc=0; "$ST" identify t.csv --config no-such-config --out bad.csv 2> err.txt || rc=$?
[ "$rc" = 2 ] || fail "an unknown --config name gave exit status $rc, not 2"
grep -q "ats3-scns" err.txt || fail "the error for an unknown --config name does not list the bundled ones"
step "passed"
