"""What a stage adds to a run's report.json and timings: a ``Record`` on the stage's output. No stage
changes a dict of the run; the recipe (``rayinit.run``) merges the records in the order of the stages,
and stage 5 writes report.json from them (``rayinit.stages.export``)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Record:
    """``report``: entries of report.json (a dict where report.json already has one adds its keys there,
    e.g. stage 4's "refined_from" in stage 3's "prediction" "guidance"); ``timings``: seconds per step."""

    report: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def merged(self, other: Record) -> Record:
        """A new record: ``other``'s entries over these (a key already here keeps its place, a new one
        comes after); neither record is changed."""
        return Record(_merged(self.report, other.report), {**self.timings, **other.timings})


def _merged(old: dict, new: dict) -> dict:
    out = dict(old)
    for key, value in new.items():
        nested = isinstance(old.get(key), dict) and isinstance(value, dict)
        out[key] = _merged(old[key], value) if nested else value
    return out
