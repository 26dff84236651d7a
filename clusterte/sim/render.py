"""Pictures of a rollout with pybullet's software renderer (works headless, no GPU)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
from PIL import Image

from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.world import HexapodWorld, SimSettings


def _frame(world: HexapodWorld, size: tuple[int, int], target) -> np.ndarray:
    w, h = size
    view = pb.computeViewMatrixFromYawPitchRoll(
        target, 0.9, 35, -30, 0, 2, physicsClientId=world.client
    )
    proj = pb.computeProjectionMatrixFOV(50, w / h, 0.05, 10, physicsClientId=world.client)
    img = pb.getCameraImage(
        w, h, view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=world.client
    )
    return np.reshape(img[2], (h, w, 4))[:, :, :3].astype(np.uint8)


def render_rollout(
    spec: ConditionSpec,
    params: np.ndarray,
    png: Path | str,
    gif: Path | str | None = None,
    settings: SimSettings | None = None,
    size=(480, 360),
    frames: int = 24,
) -> dict:
    """Run one policy from a reset; write the final frame (PNG) and optionally a GIF.

    The GIF's frames are evenly spaced over the whole action (with the settings' protocol: the
    policy then the neutral hold, or the settle then the policy), the camera following the body.
    """
    settings = settings or SimSettings()
    with HexapodWorld(spec, settings) as world:
        world.reset()
        shots: list[np.ndarray] = []
        on_step = None
        if gif is not None:
            n_total = round(settings.policy_duration / settings.timestep) + round(
                settings.settle_duration / settings.timestep
            )
            every = max(1, n_total // max(1, frames))

            def on_step(step: int) -> None:
                if step % every == every - 1:
                    x, y, _ = world.pose()
                    shots.append(_frame(world, size, (x, y, 0.05)))

        roll = world.rollout(params, on_step)
        x, y, _ = world.pose()
        Image.fromarray(_frame(world, size, (x, y, 0.05))).save(png)
        if gif is not None and shots:
            Image.fromarray(shots[0]).save(
                gif,
                save_all=True,
                append_images=[Image.fromarray(s) for s in shots[1:]],
                duration=120,
                loop=0,
            )
    return {
        "dx": roll.dx,
        "dy": roll.dy,
        "dyaw": roll.dyaw,
        "flipped": roll.flipped,
        "png": str(png),
        "gif": str(gif) if gif else None,
    }
