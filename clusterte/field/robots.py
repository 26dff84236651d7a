"""Simulated deployed robots that adapt over the field service (``clusterte field-sim``).

Each robot is a fleet robot's job (its hidden situation, its deployed physics and odometry,
its targets and planner seed) whose episode runs on the service instead of in process:
:func:`clusterte.adapt.episode.drive_episode` with a :class:`~clusterte.field.RemoteSession`.
For the same job the rows equal :func:`clusterte.fleet.run_robot`'s (``plan_seconds`` aside).
This module imports the simulator; :mod:`clusterte.field` does not.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pandas as pd

from clusterte.adapt.episode import drive_episode
from clusterte.field._client import FieldClient
from clusterte.fleet import RobotJob, deployed_robot, tag_steps

__all__ = ["run_field_robot"]


def run_field_robot(
    job: RobotJob,
    client: FieldClient,
    repertoire_id: str,
    model: int | str = "current",
    close: bool = True,
    action_seconds: float = 0.0,
    on_step: Callable[[dict], None] | None = None,
) -> tuple[pd.DataFrame, dict]:
    """Run ``job``'s robot over the service: open a session, drive the episode, close it.

    ``action_seconds`` paces the robot like a real one: after each observed action it waits
    that long (a real action takes seconds, the simulated one milliseconds). ``on_step(row)``
    is called after each observed action (before the pause).

    Returns
    -------
    steps : DataFrame
        :func:`clusterte.fleet.run_robot`'s rows, ``experience_id`` the session's id.
    record : dict
        The session's record (pinned ``model_version``) and, with ``close``, its close report
        under ``"closed"``.
    """
    session = client.open(
        job.robot_id, job.method, repertoire_id, model=model, seed=job.seed, replicate=job.replicate
    )
    with deployed_robot(job) as (world, task, measure):

        def after(row: dict) -> None:
            if on_step is not None:
                on_step(row)
            if action_seconds > 0:
                time.sleep(action_seconds)

        steps = drive_episode(world, session, task, on_step=after, measure=measure)
    record = dict(session.record)
    if close:
        record["closed"] = session.close()
    tagged = tag_steps(steps, job)
    tagged["experience_id"] = session.session_id
    return tagged, record
