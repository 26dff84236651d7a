"""The simulated fleet's upload: one experience per robot episode, from its step log."""

from __future__ import annotations

import numpy as np
import pandas as pd

from clusterte.archive._schema import IngestReport, experience_frame
from clusterte.archive._store import ExperienceArchive


def episode_experience(
    steps: pd.DataFrame,
    robot_id: str,
    experience_id: str,
    batch: str,
    repertoire_id: str,
    duration: float,
) -> pd.DataFrame:
    """One episode's step log as a schema-conforming experience.

    Parameters
    ----------
    steps : pandas.DataFrame, shape (n, ...)
        The episode's rows (:func:`clusterte.adapt.episode.run_episode` or
        :meth:`clusterte.adapt.AdaptationSession.steps`), with at least ``step, policy_id, dx,
        dy, dyaw, start_x, start_y, start_yaw, time`` (``time``: at the action's end).
    robot_id, experience_id, batch, repertoire_id : str
    duration : float
        Seconds per action, subtracted from ``time`` (the archive holds start times).

    Returns
    -------
    pandas.DataFrame
        :func:`experience_frame` of the rows with a finite outcome, renumbered 0..m-1 in step
        order (m = 0: nothing to upload).
    """
    if steps.empty:
        return experience_frame(robot_id, experience_id, [], [], [], [], batch, repertoire_id)
    finite = np.isfinite(steps[["dx", "dy", "dyaw"]].to_numpy(float)).all(axis=1)
    g = steps[finite].sort_values("step")
    return experience_frame(
        robot_id,
        experience_id,
        g["policy_id"].to_numpy(),
        g[["dx", "dy", "dyaw"]].to_numpy(),
        g[["start_x", "start_y", "start_yaw"]].to_numpy(),
        (g["time"] - duration).to_numpy(),
        batch,
        repertoire_id,
    )


def upload_fleet_steps(
    archive: ExperienceArchive, steps: pd.DataFrame, batch: str, duration: float
) -> IngestReport:
    """Upload a fleet batch's step log: each robot episode's actions become one experience.

    Parameters
    ----------
    archive : ExperienceArchive
        Where the experiences go.
    steps : pandas.DataFrame, shape (N, ...)
        The step log of the batch (``run_robot_batch`` output), one row per executed action,
        with at least ``robot_id, experience_id, step, policy_id, dx, dy, dyaw, start_x,
        start_y, start_yaw, time``. ``time`` is the simulated time at the action's end.
    batch : str
        Upload batch id of every row.
    duration : float
        Seconds per action (policy duration + settle time): subtracted from ``time`` so the
        archive holds each action's start time.

    Returns
    -------
    IngestReport
        The archive's report; an empty one (nothing written) when no action had a finite outcome.

    Notes
    -----
    Flips are data: a flipped action is uploaded with the displacement it measured (where the
    robot ended up before it was put back on its feet). Rows with a non-finite outcome are
    dropped and the remaining steps of an episode are renumbered 0..n-1 in step order; episodes
    with no such step are left out. Episodes are uploaded in (robot_id, experience_id) order.
    """
    frames = []
    for (robot, exp), g in steps.groupby(["robot_id", "experience_id"], sort=True):
        frame = episode_experience(g, robot, exp, batch, archive.repertoire_id, duration)
        if len(frame):
            frames.append(frame)
    if not frames:
        return IngestReport(str(batch), None, 0, 0, (), ())
    return archive.append(pd.concat(frames, ignore_index=True), batch)
