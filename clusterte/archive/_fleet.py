"""The simulated fleet's upload: one experience per robot episode, from its step log."""

from __future__ import annotations

import pandas as pd

from clusterte.archive._schema import IngestReport, experience_frame
from clusterte.archive._store import ExperienceArchive


def upload_fleet_steps(
    archive: ExperienceArchive, steps: pd.DataFrame, batch: str, duration: float
) -> IngestReport:
    """Upload a fleet batch's step log: each robot episode's valid actions become one experience.

    Parameters
    ----------
    archive : ExperienceArchive
        Where the experiences go.
    steps : pandas.DataFrame, shape (N, ...)
        The step log of the batch (``run_robot_batch`` output), one row per executed action,
        with at least ``robot_id, experience_id, step, valid, policy_id, dx, dy, dyaw, start_x,
        start_y, start_yaw, time``. ``time`` is the simulated time at the action's end.
    batch : str
        Upload batch id of every row.
    duration : float
        Seconds per action (policy duration + settle time): subtracted from ``time`` so the
        archive holds each action's start time.

    Returns
    -------
    IngestReport
        The archive's report; an empty one (nothing written) when no action was valid.

    Notes
    -----
    Rows with ``valid == False`` (flipped robot, non-finite pose) are dropped and the remaining
    steps of an episode are renumbered 0..n-1 in step order; episodes with no valid step are
    left out. Episodes are uploaded in (robot_id, experience_id) order.
    """
    frames = []
    for (robot, exp), g in steps.groupby(["robot_id", "experience_id"], sort=True):
        g = g[g["valid"]].sort_values("step")
        if g.empty:
            continue
        frames.append(
            experience_frame(
                robot,
                exp,
                g["policy_id"].to_numpy(),
                g[["dx", "dy", "dyaw"]].to_numpy(),
                g[["start_x", "start_y", "start_yaw"]].to_numpy(),
                (g["time"] - duration).to_numpy(),
                batch,
                archive.repertoire_id,
            )
        )
    if not frames:
        return IngestReport(str(batch), None, 0, 0, (), ())
    return archive.append(pd.concat(frames, ignore_index=True), batch)
