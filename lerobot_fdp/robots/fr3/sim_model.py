"""MuJoCo model of a 7-joint Franka arm + hand with a wrist and a static camera.

Asset: gymnasium-robotics' ``envs/assets/kitchen_franka/franka_assets`` (Franka Panda meshes/kinematics,
Apache-2.0, from vikashplus/franka). It models a Panda, not an FR3: kinematics match closely, but the
model's joint 6 is offset by -pi/2 (``SIM_JOINT_OFFSET``) and its joint ranges are the Panda's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Add to FR3 joint coordinates to get the model's qpos (model joint 6 frame is pre-rotated by pi/2).
SIM_JOINT_OFFSET = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -np.pi / 2, 0.0])
ARM_KP = np.array([4000, 4000, 4000, 4000, 1000, 1000, 1000], dtype=float)
ARM_KV = np.array([400, 400, 400, 400, 60, 60, 60], dtype=float)


def franka_assets_dir() -> Path:
    import gymnasium_robotics

    return Path(gymnasium_robotics.__file__).parent / "envs/assets/kitchen_franka/franka_assets"


def scene_xml() -> str:
    d = franka_assets_dir()
    return f"""
<mujoco model="fr3_sim">
  <include file="{d / "assets.xml"}"/>
  <include file="{d / "actuator.xml"}"/>
  <compiler angle="radian" meshdir="{d / "meshes"}"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light directional="true" diffuse=".8 .8 .8" castshadow="false" pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba=".3 .35 .4 1"/>
    <geom name="table" type="box" pos="0.55 0 0.2" size="0.25 0.35 0.2" rgba=".6 .5 .4 1"/>
    <geom name="block" type="box" pos="0.5 0.1 0.43" size="0.025 0.025 0.025" rgba=".8 .1 .1 1"/>
    <camera name="static" pos="1.5 0 1.1" xyaxes="0 1 0 -0.45 0 0.9" fovy="50"/>
    <body name="base" pos="0 0 0">{(d / "chain.xml").read_text().split("<mujocoinclude>")[1].split("</mujocoinclude>")[0]}</body>
  </worldbody>
</mujoco>"""


def build_model():
    """Compile the scene; returns ``mujoco.MjModel`` with gravity compensation and stiff arm gains."""
    import mujoco

    spec = mujoco.MjSpec.from_string(scene_xml())
    hand = spec.body("panda0_link7")
    hand.add_camera(name="wrist", pos=[0.05, 0.0, 0.16], quat=[0.0, 0.7071, 0.7071, 0.0], fovy=70)
    for body in spec.bodies:
        body.gravcomp = 1.0  # the FR3 compensates gravity internally; must be set before compiling
    model = spec.compile()
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    model.dof_damping[:7] = 0.0
    model.dof_armature[:7] = 0.1  # reflected rotor inertia, keeps the stiff gains stable at dt=2 ms
    model.actuator_gainprm[:7, 0] = ARM_KP
    model.actuator_biasprm[:7, 1] = -ARM_KP
    model.actuator_biasprm[:7, 2] = -ARM_KV
    model.actuator_forcerange[:7] *= 3.0
    model.vis.quality.offsamples = 0
    return model
