"""Stages that run side by side (issue #30's budget): a table submitted twice in one process is
rolled out once, and a failed or vanished one is submitted again."""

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


def test_a_table_is_submitted_once_per_process_unless_it_failed_or_vanished(tmp_path):
    from flows import conditions

    path = tmp_path / "table.parquet"
    submitted = []

    def submit(name="Running"):
        submitted.append(_Future(_State(name)))
        return submitted[-1]

    first = conditions._submit_once(path, submit)
    assert conditions._submit_once(path, submit) is first and len(submitted) == 1
    first.state = _State("Failed")
    retried = conditions._submit_once(path, submit)
    assert retried is not first and len(submitted) == 2
    retried.state = _State("Completed")  # completed, but its file is gone: roll it out again
    assert conditions._submit_once(path, submit) is not retried and len(submitted) == 3
    done = submitted[-1]
    done.state = _State("Completed")
    path.write_bytes(b"x")
    assert conditions._submit_once(path, submit) is done and len(submitted) == 3
    conditions._SUBMITTED.pop(path)
