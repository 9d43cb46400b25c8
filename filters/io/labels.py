"""Per-row labels: which source and slit made each pulse (labels CSV, truth rows)."""
from __future__ import annotations


def read_labels(path, n_rows: int):
    """``(sources, slits)`` from a labels CSV (columns ``source``, ``slit``)."""
    import numpy as np

    from spintrack.models.errors import InputError, read_input_text

    text = read_input_text(path)
    header = None
    sources, slits = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if header is None:
            header = fields
            if "source" not in header or "slit" not in header:
                raise InputError(path, lineno, "labels need the columns 'source' and 'slit'")
            i_src, i_slit = header.index("source"), header.index("slit")
            continue
        if len(fields) != len(header):
            raise InputError(path, lineno, f"expected {len(header)} fields, got {len(fields)}")
        src = fields[i_src]
        sl = fields[i_slit]
        try:
            slit = int(sl) if sl else 0
        except ValueError:
            raise InputError(path, lineno, f"slit must be an integer 0-3, got {sl!r}") from None
        if slit not in (0, 1, 2, 3):
            raise InputError(path, lineno, f"slit must be 0-3, got {slit}")
        sources.append(src if src and src.lower() not in ("none", "null") else None)
        slits.append(slit)
    if header is None:
        raise InputError(path, None, "empty labels file")
    if len(sources) != n_rows:
        raise InputError(path, None, f"{len(sources)} label rows for a tape of {n_rows} rows")
    return sources, np.asarray(slits, dtype=np.int64)


def _truth_rows(path, n_rows: int) -> list:
    """The ``rows`` of a ``spintrack-truth/1`` document, one per tape row (else ``file: reason``)."""
    from spintrack.models.errors import InputError, read_json

    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != "spintrack-truth/1" or not isinstance(doc.get("rows"), list):
        raise InputError(path, None, "not a spintrack-truth/1 document with rows")
    rows = doc["rows"]
    if len(rows) != n_rows:
        raise InputError(path, None, f"truth has {len(rows)} rows, the tape {n_rows}")
    return rows


def read_truth_labels(path, n_rows: int):
    """``(sources, slits)`` from a ``spintrack-truth/1`` document's ``rows``."""
    import numpy as np

    rows = _truth_rows(path, n_rows)
    return [r.get("source") for r in rows], np.asarray([r.get("slit") or 0 for r in rows], dtype=np.int64)


def read_truth_blends(path, n_rows: int):
    """``(n_rows,)`` bool: the rows a ``spintrack-truth/1`` document marks as blends (the optional row key
    ``blend``, the merged sources); a document written before the key existed has none."""
    import numpy as np

    return np.asarray([bool(r.get("blend")) for r in _truth_rows(path, n_rows)], dtype=bool)
