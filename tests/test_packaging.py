"""`pip install .` gives a working op3mjx: a wheel built from the project's files, installed into a fresh venv,
imports and builds the robot model from its packaged MJCF, from a working directory outside the repository.

The build runs without build isolation (setuptools >= 70.1 from the test extra: `pip install -e '.[test]'`) and
the venv borrows the test interpreter's packages (jax, mujoco, ...) through a .pth file, so nothing is
downloaded. A venv made from a venv's python gets the base interpreter's site-packages with
--system-site-packages, not the parent venv's, hence the .pth file.
"""

import importlib.metadata
import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "op3mjx", "experiments", "benchmarks")  # what pyproject's packages.find reads

_IMPORT_AND_BUILD = """
import json
import mujoco
import op3mjx
from op3mjx import robot, scene
model = scene.build_model("paper")
hinges = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
actuated = [model.joint(model.actuator_trnid[a, 0]).name for a in range(model.nu)]
print(json.dumps({"package": op3mjx.__file__, "robot_xml": str(scene.ROBOT_XML), "hinges": hinges,
                  "actuated": actuated, "joint_names": list(robot.JOINT_NAMES)}))
"""


def _run(cmd, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kwargs)
    assert done.returncode == 0, f"{cmd} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done


@pytest.mark.slow
def test_wheel_installs_into_a_fresh_venv_and_builds_the_robot(tmp_path):
    have = tuple(int(part) for part in importlib.metadata.version("setuptools").split(".")[:2])
    assert have >= (70, 1), f"setuptools {have} cannot build a wheel without the 'wheel' package: pip install -e '.[test]'"
    source = tmp_path / "source"  # a copy, so the build leaves no build/ or egg-info in the checkout
    source.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, source / name, ignore=ignore)
        else:
            shutil.copy2(src, source / name)
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "--wheel-dir", str(wheels), str(source)])
    (wheel,) = wheels.glob("op3mjx-*.whl")
    assert "op3mjx/assets/op3.xml" in zipfile.ZipFile(wheel).namelist()

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    venv_site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    parent = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib"), *site.getsitepackages()}
    if site.ENABLE_USER_SITE:
        parent.add(site.getusersitepackages())
    (venv_site / "test_parent_packages.pth").write_text("".join(f"{p}\n" for p in sorted(parent)))
    _run([str(python), "-m", "pip", "install", "--no-deps", "--no-index", str(wheel)])

    outside = tmp_path / "elsewhere"  # not the repo, so `import op3mjx` cannot find the checkout
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = _run([str(python), "-c", _IMPORT_AND_BUILD], cwd=outside, env=env).stdout
    found = json.loads(out.strip().splitlines()[-1])
    assert Path(found["package"]).is_relative_to(venv_site), found["package"]  # the wheel's copy, not the checkout
    assert Path(found["robot_xml"]).is_relative_to(venv_site) and Path(found["robot_xml"]).is_file()
    assert len(found["hinges"]) == 20 and found["actuated"] == found["hinges"] == found["joint_names"]
