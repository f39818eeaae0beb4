"""Render the dual arm at its ``home`` keyframe with MuJoCo's own offscreen renderer.

Writes ``docs/robot.png`` (800 x 600 by default). Needs an offscreen OpenGL from Debian packages:

    apt-get update && apt-get install -y libosmesa6 libgl1-mesa-dri libegl1

and then either software OSMesa (any machine) or EGL (a GPU machine):

    MUJOCO_GL=osmesa python scripts/render_robot.py            # the default set below
    MUJOCO_GL=egl    python scripts/render_robot.py --out docs/robot.png

With OSMesa, ``PYOPENGL_PLATFORM=osmesa`` is set too. Not run by the tests (CI may lack OpenGL).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

# MuJoCo picks its GL backend at import time, so these must be set before `import mujoco`.
os.environ.setdefault("MUJOCO_GL", "osmesa")
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

ROOT = pathlib.Path(__file__).resolve().parent.parent


def render(width: int = 800, height: int = 600):
    """RGB image (height, width, 3) uint8 of the robot at home, free camera front-left."""
    import mujoco

    from hqp_jax import robot as robot_mod

    robot = robot_mod.load()
    model = robot.model
    data = mujoco.MjData(model)
    data.qpos[:] = robot.home
    mujoco.mj_forward(model, data)
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    # Look at the torso from the front-left, slightly above.
    cam.lookat[:] = data.xpos[torso] + [0.0, 0.0, 0.05]
    cam.distance = 2.9
    # MuJoCo's free camera looks along (cos el cos az, cos el sin az, sin el): az = -145 deg puts
    # it on the +x (front), +y (left) side of the robot, looking back at the chest.
    cam.azimuth = -145.0  # [deg]
    cam.elevation = -12.0  # [deg]
    # Brighter headlight than the model's default so the software renderer's image is not dim.
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.6

    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 1  # show the end-effector sites
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        renderer.update_scene(data, camera=cam, scene_option=opt)
        return renderer.render()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "docs" / "robot.png"))
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--height", type=int, default=600)
    args = p.parse_args(argv)
    import matplotlib.image

    img = render(args.width, args.height)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(out, img)
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}, MUJOCO_GL={os.environ['MUJOCO_GL']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
