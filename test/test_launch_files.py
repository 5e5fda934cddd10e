"""launch/: the ROS 2 Python launch files. ``launch`` and ``launch_ros`` are not on PyPI, so each file is
imported with stand-in modules (put in sys.modules by this test only) that record the actions; every
Node action must name an executable that setup.py installs, a params file that exists, parameters the
node declares, and launch arguments that the file declares."""
from __future__ import annotations

import importlib.util
import runpy
import sys
import types
from pathlib import Path

import pytest
import setuptools
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch"
NODES = ["bag_player", "correspondence_generator", "depth_renderer", "extractor_trainer", "localizer"]


class Recorded:
    """A stand-in action or substitution: keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchDescription(Recorded):
    pass


class DeclareLaunchArgument(Recorded):
    pass


class LaunchConfiguration(Recorded):
    pass


class NodeAction(Recorded):
    pass


@pytest.fixture
def stand_ins(monkeypatch):
    """launch / launch_ros stand-ins in sys.modules, removed with every module the files load."""
    mods = {
        "launch": types.ModuleType("launch"), "launch.actions": types.ModuleType("launch.actions"),
        "launch.substitutions": types.ModuleType("launch.substitutions"),
        "launch_ros": types.ModuleType("launch_ros"), "launch_ros.actions": types.ModuleType("launch_ros.actions"),
    }
    mods["launch"].LaunchDescription = LaunchDescription
    mods["launch.actions"].DeclareLaunchArgument = DeclareLaunchArgument
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch_ros.actions"].Node = NodeAction
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.delitem(sys.modules, "icdc_launch", raising=False)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the launch files add their directory
    yield
    sys.modules.pop("icdc_launch", None)


def console_scripts() -> dict[str, str]:
    """setup.py's console_scripts (name → target), from running setup.py with setup() captured."""
    captured = {}
    orig = setuptools.setup
    setuptools.setup = lambda **kw: captured.update(kw)
    try:
        runpy.run_path(str(REPO / "setup.py"), run_name="__main__")
    finally:
        setuptools.setup = orig
    return dict(e.replace(" ", "").split("=", 1) for e in captured["entry_points"]["console_scripts"])


def describe(path: Path) -> tuple[list[NodeAction], set[str]]:
    spec = importlib.util.spec_from_file_location(f"launch_file_{path.name.split('.')[0]}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    desc = module.generate_launch_description()
    assert isinstance(desc, LaunchDescription)
    actions = list(desc.args[0])
    declared = {a.args[0] for a in actions if isinstance(a, DeclareLaunchArgument)}
    return [a for a in actions if isinstance(a, NodeAction)], declared


def configurations(value) -> set[str]:
    """Names of the LaunchConfigurations in a (nested) action argument."""
    if isinstance(value, LaunchConfiguration):
        return {value.args[0]}
    if isinstance(value, dict):
        return set().union(*map(configurations, value.values())) if value else set()
    if isinstance(value, (list, tuple)):
        return set().union(*map(configurations, value)) if value else set()
    return set()


def launch_files() -> list[Path]:
    return sorted(LAUNCH.glob("*.launch.py"))


def test_graph_and_each_node_have_a_launch_file():
    names = {p.name for p in launch_files()}
    assert "icdc_graph.launch.py" in names and {f"{n}.launch.py" for n in NODES} <= names


@pytest.mark.parametrize("path", launch_files(), ids=lambda p: p.name)
def test_launch_file_describes_installed_nodes(stand_ins, path):
    from icdc_ros.nodes import (bag_player, correspondence_generator, depth_renderer, extractor_trainer, live_view,
                                localizer)

    tables = {m.NODE_NAME: m.PARAMS for m in (bag_player, correspondence_generator, depth_renderer,
                                                extractor_trainer, live_view, localizer)}
    scripts = console_scripts()
    nodes, declared = describe(path)
    expected = NODES if path.name == "icdc_graph.launch.py" else [path.name.split(".")[0]]
    assert sorted(n.kwargs["executable"] for n in nodes) == sorted(expected)
    for n in nodes:
        kw = n.kwargs
        exe = kw["executable"]
        assert kw["package"] == "icdc_ros" and scripts[exe] == f"icdc_ros.nodes.{exe}:main", exe
        files = [Path(p) for p in kw["parameters"] if isinstance(p, str)]
        assert files == [REPO / "config" / f"{exe}.yaml"] and files[0].is_file()
        assert "/**" in yaml.safe_load(files[0].read_text())  # applies under the launch file's namespace
        overrides = {k for p in kw["parameters"] if isinstance(p, dict) for k in p}
        assert overrides - {"use_sim_time"} <= set(tables[exe]), (exe, overrides)
        assert configurations(kw) <= declared, (exe, configurations(kw) - declared)


def test_graph_is_reliable_and_single_nodes_best_effort(stand_ins):
    """The graph subscribes reliably (as the main job: every frame); a node alone keeps the YAML's best effort."""
    def qos_default(path: Path) -> str:
        spec = importlib.util.spec_from_file_location("lf", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        args = [a for a in module.generate_launch_description().args[0] if isinstance(a, DeclareLaunchArgument)]
        return next(a.kwargs["default_value"] for a in args if a.args[0] == "qos_profile")

    assert qos_default(LAUNCH / "icdc_graph.launch.py") == "reliable"
    assert qos_default(LAUNCH / "localizer.launch.py") == "sensor_data"
    nodes, _ = describe(LAUNCH / "icdc_graph.launch.py")
    loc = next(n for n in nodes if n.kwargs["executable"] == "localizer")
    assert configurations(loc.kwargs["parameters"]) >= {"query_trajectory", "qos_profile"}
