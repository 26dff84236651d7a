"""Stages that run side by side (issue #30's budget): a table submitted twice in one process is
rolled out once, and a failed one is submitted again."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class _State:
    name: str

    def is_completed(self) -> bool:
        return self.name == "Completed"

    def is_failed(self) -> bool:
        return self.name == "Failed"

    def is_crashed(self) -> bool:
        return self.name == "Crashed"

    def is_cancelled(self) -> bool:
        return self.name == "Cancelled"


@dataclass
class _Future:
    state: _State


def test_a_table_is_submitted_once_per_process_unless_it_failed(tmp_path):
    from flows import conditions

    path = tmp_path / "table.parquet"
    submitted = []

    def submit():
        submitted.append(_Future(_State("Running")))
        return submitted[-1]

    first = conditions._submit_once(path, submit)
    assert conditions._submit_once(path, submit) is first and len(submitted) == 1
    for failed in ("Failed", "Crashed", "Cancelled"):
        submitted[-1].state = _State(failed)
        again = conditions._submit_once(path, submit)
        assert again is submitted[-1] and len(set(map(id, submitted))) == len(submitted)
    n = len(submitted)
    submitted[-1].state = _State("Completed")
    assert conditions._submit_once(path, submit) is submitted[-1] and len(submitted) == n
    other = conditions._submit_once(tmp_path / "other.parquet", submit)
    assert other is submitted[-1] and len(submitted) == n + 1
    conditions._SUBMITTED.pop(path)
    conditions._SUBMITTED.pop(tmp_path / "other.parquet")
