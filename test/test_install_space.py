"""The package runs from a catkin install space, with no source tree behind it.

A copy of the package (links dereferenced) is built and installed into a temporary prefix with
``catkin_make install``; the copy and its build folders are then deleted, so nothing can fall
back on a source tree. From the install space alone (its ``setup.bash`` in a clean environment):
the modules and the data folder resolve into the prefix, and ``run_demo.py`` runs the mock PSM,
the simulated probe and the localisation node (scan mode, the demo's target) once on a master of its
own, and the run localises the source.
"""
import json
import os
import shutil
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ITEMS = ("package.xml", "CMakeLists.txt", "setup.py", "src", "scripts", "launch", "config", "urdf", "msg",
         "env-hooks", "policies")


def _tools_missing():
    missing = [t for t in ("catkin_make", "roslaunch", "rosrun") if shutil.which(t) is None]
    return missing


pytestmark = pytest.mark.skipif(
    bool(_tools_missing()) and os.environ.get("DVRK_RADIOGUIDE_REQUIRE_ROS") != "1",
    reason="needs ROS 1 (catkin_make, roslaunch): make test installs it")


def _clean_env(home):
    """The environment of a new shell: no workspace, no PYTHONPATH, no ROS variables."""
    return {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": home,
            "LANG": "C.UTF-8", "TMPDIR": home}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _crtk_msgs_installed(env):
    proc = subprocess.run(["bash", "-c", "rospack find crtk_msgs"], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    return proc.returncode == 0


def _run(cmd, env, cwd, log, timeout):
    with open(log, "w") as out:
        proc = subprocess.run(["bash", "-c", cmd], env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT,
                              timeout=timeout)
    with open(log) as stream:
        text = stream.read()
    return proc.returncode, text


def test_install_space_runs_the_mock_probe_and_node(tmp_path):
    assert not _tools_missing(), "ROS 1 tools missing: %s" % _tools_missing()
    home = str(tmp_path / "home")
    os.makedirs(home)
    env = _clean_env(home)
    ws = tmp_path / "ws"
    pkg = ws / "src" / "dvrk_radioguide"
    pkg.mkdir(parents=True)
    for item in ITEMS:
        src = os.path.join(ROOT, item)
        dst = str(pkg / item)
        if os.path.isdir(src):
            shutil.copytree(src, dst, symlinks=False, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy(src, dst)
    if not _crtk_msgs_installed(env):
        shutil.copytree(os.path.join(ROOT, "msg_fallback", "crtk_msgs"), str(ws / "src" / "crtk_msgs"))
        os.remove(str(ws / "src" / "crtk_msgs" / "CATKIN_IGNORE"))
    prefix = tmp_path / "install"
    venv = os.path.dirname(os.path.dirname(sys.executable))
    code, text = _run("catkin_make -DCMAKE_INSTALL_PREFIX=%s -DPYTHON_EXECUTABLE=%s -DDVRK_RADIOGUIDE_VENV=%s install"
                      % (prefix, sys.executable, venv), env, str(ws), str(tmp_path / "install.log"), 900)
    assert code == 0, "catkin_make install failed:\n" + text[-3000:]
    shutil.rmtree(str(ws))  # from here on there is no source tree to fall back on

    setup = "source %s/setup.bash && " % prefix
    code, text = _run(setup + "python3 -c 'import dvrk_radioguide, dvrk_radioguide.msg; from dvrk_radioguide import paths; "
                      "print(dvrk_radioguide.__file__); print(paths.package_root())'",
                      env, home, str(tmp_path / "paths.log"), 120)
    assert code == 0, text
    module_file, root = text.strip().splitlines()[-2:]
    assert module_file.startswith(str(prefix)), module_file
    assert root == os.path.join(str(prefix), "share", "dvrk_radioguide"), root
    for name in ("config/controller.yaml", "urdf/psm_prograsp_probe.urdf", "policies/hybrid_ppo.pt",
                 "launch/demo.launch"):
        assert os.path.isfile(os.path.join(root, name)), name

    records = tmp_path / "runs"
    master = "http://127.0.0.1:%d" % _free_port()
    # On the lockstep clock (installed with the package too): on wall time a stream starved of CPU
    # by the tests beside this one can stall long enough for the mock's wrist to fault on tracking
    # error, and this test is about the install space, not about real time.
    demo = ("export ROS_IP=127.0.0.1 ROS_MASTER_URI=%s && rosrun dvrk_radioguide run_demo.py mode:=scan noise:=paper activity_scale:=1 "
            "record_dir:=%s retract_mm:=0 sim_time:=true lockstep:=true" % (master, records))
    code, text = _run(setup + demo, env, home, str(tmp_path / "demo.log"), 600)
    assert code == 0, "the run from the install space did not localise:\n" + text[-4000:]
    assert "source localised" in text
    runs = [d for d in os.listdir(str(records)) if os.path.isfile(str(records / d / "summary.json"))]
    assert len(runs) == 1
    with open(str(records / runs[0] / "summary.json")) as f:
        assert json.load(f)["use_sim_time"] is True  # the run was on the installed clock's time
