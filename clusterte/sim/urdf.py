"""Writes the hexapod ("pexod" dimensions, DESIGN.md §3) as URDF text from parameters.

A condition that changes the body (missing legs, shortened tibiae, payload) is a different URDF;
everything else (friction, motors, slope, blocked and passive legs) is set on the loaded model.

Two shape variants (``HexapodGeometry.variant``), same joints, masses and inertias of the same
boxes:

- ``"legacy"``: every segment a 0.02 m-wide box on the segment's axis; the foot sphere centred
  at the tibia's end (0.14 m down).
- ``"pexod"``: the published pexod model's shapes (the anchor's, docs/anchor.md): coxa and femur
  boxes offset 0.01 m along the hip frame's x, the tibia a 0.025 m-wide box offset 0.0125 m, the
  foot sphere centred 0.1275 m down the tibia (same offset); a shortened tibia scales both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from clusterte.sim.conditions import ConditionSpec

# Hip positions in the body frame (x forward, y left), legs 0..5 as in DESIGN.md.
HIP_XY = ((-0.13, 0.04), (-0.01, 0.08), (0.11, 0.04), (0.11, -0.04), (-0.01, -0.08), (-0.13, -0.04))
HIP_OUTWARD_YAW = 0.3
GEOMETRIES = ("legacy", "pexod")
Geometry = Literal["legacy", "pexod"]


@dataclass(frozen=True)
class HexapodGeometry:
    body_size: tuple[float, float, float] = (0.24, 0.20, 0.04)
    body_mass: float = 1.031
    coxa: tuple[float, float] = (0.06, 0.02)  # length m, mass kg
    femur: tuple[float, float] = (0.085, 0.184)
    tibia: tuple[float, float] = (0.14, 0.04)
    foot_radius: float = 0.025
    segment_width: float = 0.02
    effort: float = 30.0
    velocity: float = 7.0
    hip_limit: float = np.pi / 2
    pitch_limit: float = np.pi / 4
    tibia_scale: dict[int, float] = field(default_factory=dict)
    missing_legs: tuple[int, ...] = ()
    payload_mass: float = 0.0
    payload_offset: tuple[float, float] = (0.0, 0.0)
    # Shape details (the "pexod" variant sets the published values; see the module docstring).
    segment_offset: float = 0.0  # x offset of the coxa and femur boxes in their link frames
    tibia_offset: float = 0.0  # x offset of the tibia box and the foot sphere
    tibia_width: float = 0.02
    foot_depth: float = 0.14  # foot sphere centre below the knee, unshortened tibia

    @classmethod
    def variant(cls, name: Geometry = "legacy", **kw) -> HexapodGeometry:
        if name == "legacy":
            return cls(**kw)
        if name == "pexod":
            return cls(
                segment_offset=0.01, tibia_offset=0.0125, tibia_width=0.025, foot_depth=0.1275, **kw
            )
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {name!r}")

    @classmethod
    def for_condition(cls, spec: ConditionSpec, variant: Geometry = "legacy") -> HexapodGeometry:
        return cls.variant(
            variant,
            tibia_scale=dict(spec.shortened_legs),
            missing_legs=tuple(spec.missing_legs),
            payload_mass=spec.payload.mass,
            payload_offset=tuple(spec.payload.offset),
        )


def leg_side(leg: int) -> int:
    """+1 for the left legs (0-2), -1 for the right legs (3-5)."""
    return 1 if leg < 3 else -1


def hip_frame_yaw(leg: int) -> float:
    """Yaw of the hip frame: the leg extends along +y (left) or -y (right) of that frame."""
    outward = {0: HIP_OUTWARD_YAW, 2: -HIP_OUTWARD_YAW, 3: HIP_OUTWARD_YAW, 5: -HIP_OUTWARD_YAW}
    return outward.get(leg, 0.0)


def _box_inertia(mass: float, sx: float, sy: float, sz: float) -> str:
    ixx = mass * (sy**2 + sz**2) / 12
    iyy = mass * (sx**2 + sz**2) / 12
    izz = mass * (sx**2 + sy**2) / 12
    return (
        f'<inertial><origin xyz="0 0 0"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>'
    )


def _link(
    name: str,
    mass: float,
    size: tuple[float, float, float],
    xyz: tuple[float, ...],
    extra: str = "",
) -> str:
    sx, sy, sz = size
    x, y, z = xyz
    inertia = _box_inertia(mass, sx, sy, sz).replace(
        '<origin xyz="0 0 0"/>', f'<origin xyz="{x:.6g} {y:.6g} {z:.6g}"/>'
    )
    box = f'<origin xyz="{x:.6g} {y:.6g} {z:.6g}"/><geometry><box size="{sx:.6g} {sy:.6g} {sz:.6g}"/></geometry>'
    return (
        f'<link name="{name}">{inertia}<visual>{box}</visual>'
        f"<collision>{box}</collision>{extra}</link>"
    )


def _joint(
    name: str, parent: str, child: str, xyz, rpy, axis, limit: float, g: HexapodGeometry
) -> str:
    return (
        f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]:.6g} {xyz[1]:.6g} {xyz[2]:.6g}" rpy="{rpy[0]:.6g} {rpy[1]:.6g} {rpy[2]:.6g}"/>'
        f'<axis xyz="{axis[0]:g} {axis[1]:g} {axis[2]:g}"/>'
        f'<limit lower="{-limit:.6g}" upper="{limit:.6g}" effort="{g.effort:g}" velocity="{g.velocity:g}"/></joint>'
    )


def joint_name(leg: int, j: int) -> str:
    return f"leg{leg}_{('hip', 'pitch1', 'pitch2')[j]}"


def hexapod_urdf(g: HexapodGeometry) -> str:
    """URDF text of the hexapod with geometry ``g``; joint names from :func:`joint_name`."""
    w = g.segment_width
    parts = [
        '<?xml version="1.0"?><robot name="pexod">',
        _link("body", g.body_mass, g.body_size, (0, 0, 0)),
    ]
    for leg, (hx, hy) in enumerate(HIP_XY):
        if leg in g.missing_legs:
            continue
        s = leg_side(leg)
        lc, mc = g.coxa
        lf, mf = g.femur
        scale = g.tibia_scale.get(leg, 1.0)
        lt, mt = g.tibia[0] * scale, g.tibia[1]
        so, to, tw = g.segment_offset, g.tibia_offset, g.tibia_width
        parts.append(_link(f"leg{leg}_coxa", mc, (w, lc, w), (so, s * lc / 2, 0)))
        parts.append(_link(f"leg{leg}_femur", mf, (w, lf, w), (so, s * lf / 2, 0)))
        r = g.foot_radius
        fz = g.foot_depth * scale  # legacy: foot_depth is the tibia's length, so fz == lt
        at = f'<origin xyz="{to:.6g} 0 {-fz:.6g}"/>'
        foot = (
            f'<collision>{at}<geometry><sphere radius="{r:g}"/></geometry></collision>'
            f'<visual>{at}<geometry><sphere radius="{r:g}"/></geometry></visual>'
        )
        parts.append(_link(f"leg{leg}_tibia", mt, (tw, tw, lt), (to, 0, -lt / 2), extra=foot))
        parts.append(
            _joint(
                joint_name(leg, 0),
                "body",
                f"leg{leg}_coxa",
                (hx, hy, 0),
                (0, 0, hip_frame_yaw(leg)),
                (0, 0, 1),
                g.hip_limit,
                g,
            )
        )
        parts.append(
            _joint(
                joint_name(leg, 1),
                f"leg{leg}_coxa",
                f"leg{leg}_femur",
                (0, s * lc, 0),
                (0, 0, 0),
                (s, 0, 0),
                g.pitch_limit,
                g,
            )
        )
        parts.append(
            _joint(
                joint_name(leg, 2),
                f"leg{leg}_femur",
                f"leg{leg}_tibia",
                (0, s * lf, 0),
                (0, 0, 0),
                (-s, 0, 0),
                g.pitch_limit,
                g,
            )
        )
    if g.payload_mass > 0:
        ox, oy = g.payload_offset
        zt = g.body_size[2] / 2 + 0.01
        parts.append(
            _link("payload", g.payload_mass, (0.04, 0.04, 0.02), (0, 0, 0))
            .replace("<collision>", "<!--")
            .replace("</collision>", "-->")
        )
        parts.append(
            f'<joint name="payload_mount" type="fixed"><parent link="body"/><child link="payload"/>'
            f'<origin xyz="{ox:.6g} {oy:.6g} {zt:.6g}"/></joint>'
        )
    parts.append("</robot>")
    # One element per line: pybullet's URDF reader fails on some long single-line files.
    return "\n".join(parts)
