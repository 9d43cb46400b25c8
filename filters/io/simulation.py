"""A simulation as the project's files: its tape and its truth document (formats.md)."""
from __future__ import annotations

import json


def _is_explorer(scenario) -> bool:
    return getattr(scenario, "kind", "slit-scanner") == "explorer"


def simulation_to_tape(scenario, sim):
    from spintrack.filters.io.tape import TAPE_FORMAT, Tape

    spacecraft, sensor = ("Explorer XI", "sun-earth") if _is_explorer(scenario) else ("ATS-3", "slit-scanner")
    metadata = {"format": TAPE_FORMAT, "epoch": sim.epoch, "spacecraft": spacecraft, "sensor": sensor,
                "scenario": scenario.name, "config": scenario.config}
    return Tape(epoch=sim.epoch, metadata=metadata, set_id=sim.set_id, t=sim.t, kind=sim.kind,
                width=sim.width, amplitude=sim.amplitude)


def truth_document(sim) -> dict:
    if hasattr(sim, "truth_document"):          # Explorer XI: rows carry the event and its amplitude
        return sim.truth_document()
    doc = dict(sim.truth)
    doc["rows"] = [{"source": s, "slit": (int(sl) if sl else None), "t_true": (None if t != t else float(t))}
                   for s, sl, t in zip(sim.source, sim.slit, sim.t_true)]
    for row, members in zip(doc["rows"], getattr(sim, "blend", None) or ()):
        if members:                               # optional key, only on blended rows (formats.md section 3)
            row["blend"] = list(members)
    return doc


def write_json(path, document) -> None:
    from spintrack.models.atomic import atomic_write

    with atomic_write(path) as handle:
        json.dump(document, handle, indent=1)
        handle.write("\n")
