"""Packaging: colcon (ament_python) build gives `ros2 run icdc_ros <node>` executables; pip gives the
same console scripts and the launch files; package.xml declares every ROS package the code imports;
one parameter YAML per node, applying in any namespace."""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def declared_nodes() -> list[str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "NODES" for t in node.targets):
            return [ast.literal_eval(e) for e in node.value.elts]
    raise AssertionError("setup.py has no NODES list")


def test_every_node_module_has_main_and_config():
    nodes = declared_nodes()
    assert "bag_player" in nodes
    for node in nodes:
        src = (REPO / "icdc_ros" / "nodes" / f"{node}.py").read_text()
        assert re.search(r"^def main\(", src, re.M), f"{node}.py has no main()"
        cfg = yaml.safe_load((REPO / "config" / f"{node}.yaml").read_text())
        assert list(cfg) == ["/**"] and "ros__parameters" in cfg["/**"], f"config/{node}.yaml: /** (any namespace)"


# ROS packages that only the launch files import: part of a ROS install, never on PyPI
LAUNCH_PACKAGES = {"launch", "launch_ros"}


def imported_roots(paths) -> set[str]:
    """Top-level module names that the Python files ``paths`` import (absolute imports only)."""
    roots: set[str] = set()
    for path in paths:
        for node in ast.walk(ast.parse(Path(path).read_text(), str(path))):
            if isinstance(node, ast.Import):
                roots |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                roots.add(node.module.split(".")[0])
    return roots


def ros_packages(roots: set[str]) -> set[str]:
    """The ROS packages among ``roots``: modules that a ``ros-*`` wheel provides (this environment) or
    that the ament index lists (a ROS install), plus the launch packages; never this package itself."""
    from importlib.metadata import packages_distributions

    dists = packages_distributions()
    try:
        from ament_index_python.packages import get_packages_with_prefixes

        indexed = set(get_packages_with_prefixes())
    except (ImportError, OSError):  # no ament_index_python, or no AMENT_PREFIX_PATH (not a sourced ROS install)
        indexed = set()
    found = {r for r in roots if r in indexed or any(d.lower().startswith("ros-") for d in dists.get(r, []))}
    return (found | (roots & LAUNCH_PACKAGES)) - {"icdc_ros"}


def test_package_xml_declares_every_ros_dependency():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.attrib["format"] == "3"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text.strip() for tag in ("depend", "exec_depend") for e in root.findall(tag)}
    code = imported_roots((REPO / "icdc_ros").rglob("*.py"))
    used = ros_packages(code) | ros_packages(imported_roots((REPO / "launch").glob("*.py")))
    # the rule itself: the ROS layer's packages are found, Python libraries with ROS-like names are not
    assert {"rclpy", "rcl_interfaces", "sensor_msgs", "launch_ros"} <= used and not used & {"rosbags", "mcap_ros2"}
    missing = used - deps
    assert not missing, f"package.xml lacks <exec_depend> for {sorted(missing)}"


def test_core_never_imports_rclpy():
    offenders = []
    for path in (REPO / "icdc_ros").rglob("*.py"):
        rel = path.relative_to(REPO / "icdc_ros").parts
        if rel[0] in ("ros", "nodes"):
            continue
        if re.search(r"^\s*(import|from) rclpy", path.read_text(), re.M):
            offenders.append(str(path))
    assert not offenders


def test_only_nodes_reach_the_ros_adapters():
    """Outside icdc_ros/ros and icdc_ros/nodes no module imports icdc_ros.ros; outside nodes/ (and the CLI's
    verb table, which names node modules) none imports icdc_ros.nodes: the core reaches ROS through nodes/ only."""
    ros_users, node_users = [], []
    for path in (REPO / "icdc_ros").rglob("*.py"):
        rel = path.relative_to(REPO / "icdc_ros").parts
        text = path.read_text()
        if rel[0] not in ("ros", "nodes") and re.search(r"^\s*(import|from) icdc_ros\.ros\b", text, re.M):
            ros_users.append(str(path))
        if rel[0] != "nodes" and re.search(r"^\s*(import|from) icdc_ros\.nodes\b", text, re.M):
            node_users.append(str(path))
    assert not ros_users and not node_users, (ros_users, node_users)


@pytest.mark.timeout(300)
def test_colcon_build_installs_ros2_run_executables(tmp_path):
    colcon = VENV_BIN / "colcon"
    if not colcon.exists():
        pytest.skip("colcon not installed in this environment")
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}")
    # Build from a copy of the package sources, so the build never touches the checkout.
    src = tmp_path / "src" / "icdc_ros"
    src.mkdir(parents=True)
    for item in ["package.xml", "setup.py", "setup.cfg", "resource", "icdc_ros", "config", "launch", "launch_scripts"]:
        subprocess.run(["cp", "-r", str(REPO / item), str(src / item)], check=True)
    proc = subprocess.run(
        [str(colcon), "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(tmp_path / "src"),
         "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / "install" / "icdc_ros"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "icdc_ros").is_file()
    assert (prefix / "share" / "icdc_ros" / "package.xml").is_file()
    for node in declared_nodes():
        exe = prefix / "lib" / "icdc_ros" / node
        assert exe.is_file() and os.access(exe, os.X_OK), f"lib/icdc_ros/{node} missing"
        assert (prefix / "share" / "icdc_ros" / "config" / f"{node}.yaml").is_file()
    launch = sorted(p.name for p in (REPO / "launch").glob("*.launch.py"))
    assert launch and sorted(p.name for p in (prefix / "share" / "icdc_ros" / "launch").glob("*.launch.py")) == launch
    # `ros2 run` resolves lib/<pkg>/<exe> through the ament index: emulate that lookup and run it.
    site = next((prefix / "lib").glob("python3*/site-packages"))
    run_env = dict(env, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}")
    lookup = subprocess.run([sys.executable, "-c", "from ament_index_python.packages import get_package_prefix;"
                             "print(get_package_prefix('icdc_ros'))"], env=run_env, capture_output=True, text=True)
    assert Path(lookup.stdout.strip()) == prefix, lookup.stderr
    out = subprocess.run([str(prefix / "lib" / "icdc_ros" / "icdc"), "--help"], env=run_env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "play" in out.stdout, out.stderr


def test_pip_console_scripts_and_module_entry():
    icdc = VENV_BIN / "icdc"
    if not icdc.exists():
        pytest.skip("package not pip-installed into this environment")
    for exe in ["icdc", *declared_nodes()]:
        assert (VENV_BIN / exe).exists(), f"{exe} not on PATH after pip install"
    out = subprocess.run([sys.executable, "-m", "icdc_ros", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "import-4seasons" in out.stdout


def test_every_registered_verb_has_help(capsys):
    """DESIGN §10: each available verb documents its arguments with --help (in-process; one verb also
    through ``python -m icdc_ros``, the entry point a user runs)."""
    from icdc_ros.cli import available_verbs, main as cli

    verbs = available_verbs()
    assert {"synth", "import-4seasons", "play", "extract"} <= set(verbs)
    for verb in verbs:
        with pytest.raises(SystemExit) as exc:
            cli([verb, "--help"])
        out = capsys.readouterr().out
        assert exc.value.code == 0 and "usage: icdc" in out and "--" in out, verb
    out = subprocess.run([sys.executable, "-m", "icdc_ros", "synth", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "usage: icdc" in out.stdout, out.stderr
