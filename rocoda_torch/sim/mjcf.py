"""Pieces of MJCF shared by the built-in tasks: the world, a table, cameras, primitive objects."""

from __future__ import annotations

import numpy as np

from .panda import arm_actuator_xml, arm_body_xml, arm_defaults_xml

TABLE_TOP = 0.8  # metres above the floor, as in robosuite's table-top tasks
TIMESTEP = 0.0025  # 400 Hz physics, 20 substeps per control step (robosuite uses 500 Hz; see docs/tasks.md)
CONTROL_HZ = 20.0

# Textures made by MuJoCo's builtin generators (no files), for held-out appearance tests.
TEXTURES = {
    "checker": 'builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.2 0.3 0.6" width="64" height="64"',
    "gradient": 'builtin="gradient" rgb1="0.95 0.7 0.2" rgb2="0.3 0.1 0.05" width="64" height="64"',
    "flat_noise": 'builtin="flat" mark="random" random="0.3" rgb1="0.5 0.7 0.4" markrgb="0.1 0.2 0.1" '
    'width="64" height="64"',
    "stripes": 'builtin="checker" rgb1="0.8 0.1 0.5" rgb2="0.95 0.95 0.95" width="16" height="256"',
}


def fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (cameras look along their -z)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    x = np.cross(up, back)
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    return fmt(np.concatenate((x, y)))


def camera_xml(name: str, pos, target, fovy: float = 45.0) -> str:
    return f'<camera name="{name}" pos="{fmt(pos)}" xyaxes="{lookat_xyaxes(pos, target)}" fovy="{fovy}"/>'


def box_object_xml(name: str, half_size, rgba, pos=(0, 0, 1.0), mass: float = 0.1, material: str = "") -> str:
    mat = f' material="{material}"' if material else ""
    return (
        f'<body name="{name}" pos="{fmt(pos)}"><freejoint name="{name}_joint"/>'
        f'<geom name="{name}_geom" type="box" size="{fmt(half_size)}" rgba="{fmt(rgba)}" mass="{mass}" '
        f'class="rocoda_object"{mat}/></body>'
    )


def cylinder_object_xml(name: str, radius: float, half_height: float, rgba, mass: float = 0.1) -> str:
    return (
        f'<body name="{name}" pos="0 0 1"><freejoint name="{name}_joint"/>'
        f'<geom name="{name}_geom" type="cylinder" size="{radius} {half_height}" rgba="{fmt(rgba)}" '
        f'mass="{mass}" class="rocoda_object"/></body>'
    )


def world_xml(
    model_name: str,
    *,
    arms: list[tuple[str, tuple[float, float, float], float]],
    bodies: str,
    cameras: str,
    table_size=(0.4, 0.4),
    extra_assets: str = "",
) -> str:
    """A complete model: floor, table, lights, the arms (prefix, base position, yaw) and task bodies."""
    tx, ty = table_size
    arm_bodies = "".join(arm_body_xml(prefix, pos, yaw) for prefix, pos, yaw in arms)
    actuators = "".join(arm_actuator_xml(prefix) for prefix, _, _ in arms)
    textures = "".join(
        f'<texture name="tex_{k}" type="2d" {v}/><material name="mat_{k}" texture="tex_{k}" texrepeat="2 2"/>'
        for k, v in TEXTURES.items()
    )
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <!-- No multisampling and coarser round shapes: rendering twice as fast on a CPU (llvmpipe) at the
       image sizes of behaviour cloning; set model.vis.quality.offsamples = 4 before rendering to smooth. -->
  <visual><quality shadowsize="1024" offsamples="0" numslices="12" numstacks="8"/>
    <global offwidth="1280" offheight="1280"/></visual>
  <default>
    {arm_defaults_xml()}
    <default class="rocoda_object"><geom contype="1" conaffinity="1" group="2" condim="4"
      friction="1 0.02 0.001" solref="0.01 1" solimp="0.95 0.99 0.001"/></default>
    <default class="rocoda_fixture"><geom contype="1" conaffinity="1" group="0" friction="1 0.005 0.0001"/>
    </default>
  </default>
  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33"
      width="128" height="128"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
    <material name="table_mat" rgba="0.55 0.42 0.3 1"/>
    {textures}
    {extra_assets}
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.6 2.6" dir="-0.1 0.25 -1" diffuse="0.75 0.75 0.75" ambient="0.25 0.25 0.25"
      castshadow="true"/>
    <light name="fill" pos="-0.8 0.8 2.2" dir="0.3 -0.3 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="rocoda_fixture"/>
    <body name="table" pos="0 0 {TABLE_TOP / 2}">
      <geom name="table_top" type="box" size="{tx} {ty} {TABLE_TOP / 2}" material="table_mat"
        class="rocoda_fixture"/>
    </body>
    {cameras}
    {arm_bodies}
    {bodies}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""
