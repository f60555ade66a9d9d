"""The launch files, built with recording stand-ins for ``launch`` / ``launch_ros``.

``launch`` and ``launch_ros`` are not on PyPI (a ROS 2 workspace has them from
apt), so ``generate_launch_description()`` runs against stand-in modules that
record every action and substitution.  What is checked is what ``ros2 launch``
would act on: the nodes (package, executable, name, namespace), the parameters
files, that every ``LaunchConfiguration`` is declared, and what
``ros2 launch --show-args`` prints as each argument's default (``describe()`` of
the default: a plain string prints as itself, a substitution as its class).
``ament_index_python`` is the real one, over an ament index made in ``tmp_path``.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGE = "feedback_irl_ros"


class Recorded:
    """An action or substitution: its class name and arguments."""

    kind = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs

    def describe(self) -> str:
        # what ros2launch prints for a substitution default: not a path a user could read
        return f"{self.kind}(...)"


def _recorder(kind: str, registry: list) -> type:
    def init(self: Recorded, *args: Any, **kwargs: Any) -> None:
        Recorded.__init__(self, *args, **kwargs)
        registry.append(self)

    return type(kind, (Recorded,), {"kind": kind, "__init__": init})


@pytest.fixture
def launch_stand_ins(monkeypatch, tmp_path) -> list:
    """Stand-in launch/launch_ros modules; a prefix in AMENT_PREFIX_PATH that indexes the package."""
    made: list = []
    modules = {
        name: types.ModuleType(name)
        for name in (
            "launch",
            "launch.actions",
            "launch.substitutions",
            "launch_ros",
            "launch_ros.actions",
            "launch_ros.parameter_descriptions",
            "launch_ros.substitutions",
        )
    }
    modules["launch"].LaunchDescription = lambda entities: list(entities)
    modules["launch.actions"].DeclareLaunchArgument = _recorder("DeclareLaunchArgument", made)
    modules["launch.substitutions"].LaunchConfiguration = _recorder("LaunchConfiguration", made)
    modules["launch.substitutions"].PathJoinSubstitution = _recorder("PathJoinSubstitution", made)
    modules["launch_ros.actions"].Node = _recorder("Node", made)
    modules["launch_ros.parameter_descriptions"].ParameterValue = _recorder("ParameterValue", made)
    modules["launch_ros.substitutions"].FindPackageShare = _recorder("FindPackageShare", made)
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    prefix = tmp_path / "install"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).write_text("")
    (prefix / "share" / PACKAGE / "config").mkdir(parents=True)
    (prefix / "share" / PACKAGE / "config" / "learner.yaml").write_text(
        (REPO / "config" / "learner.yaml").read_text()
    )
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    return made


def _generate(name: str) -> list:
    spec = importlib.util.spec_from_file_location(
        f"{name}_launch", REPO / "launch" / f"{name}.launch.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def _arguments(entities: list) -> dict[str, Recorded]:
    return {e.args[0]: e for e in entities if getattr(e, "kind", "") == "DeclareLaunchArgument"}


def _nodes(entities: list) -> dict[str, dict]:
    return {e.kwargs["executable"]: e.kwargs for e in entities if getattr(e, "kind", "") == "Node"}


def _show_args_default(argument: Recorded) -> str:
    """``ros2 launch --show-args``: a default is joined from its parts' descriptions."""
    default = argument.kwargs["default_value"]
    parts = default if isinstance(default, list) else [default]
    return " + ".join(f"'{p}'" if isinstance(p, str) else p.describe() for p in parts)


def test_learner_launch_declares_the_node_and_its_arguments(launch_stand_ins, tmp_path):
    entities = _generate("learner")
    nodes = _nodes(entities)
    assert set(nodes) == {"learner"}
    learner = nodes["learner"]
    assert (learner["package"], learner["name"]) == (PACKAGE, "feedback_irl")
    assert learner["namespace"].kind == "LaunchConfiguration" and learner["namespace"].args == (
        "namespace",
    )
    arguments = _arguments(entities)
    assert set(arguments) == {"namespace", "params_file", "mdp", "store_path", "record_path"}
    assert all(a.kwargs.get("description") for a in arguments.values())
    params_file = learner["parameters"][0]
    assert params_file.kind == "LaunchConfiguration" and params_file.args == ("params_file",)


def test_learner_launch_shows_its_params_file_default_as_a_path(launch_stand_ins, tmp_path):
    shown = _show_args_default(_arguments(_generate("learner"))["params_file"])
    expected = tmp_path / "install" / "share" / PACKAGE / "config" / "learner.yaml"
    assert shown == f"'{expected}'"  # not 'PathJoin(...)'


def test_demo_launch_puts_both_nodes_in_one_namespace(launch_stand_ins):
    entities = _generate("demo")
    nodes = _nodes(entities)
    assert set(nodes) == {"learner", "operator_sim"}
    assert {(n["package"], n["name"]) for n in nodes.values()} == {
        (PACKAGE, "feedback_irl"),
        (PACKAGE, "operator_sim"),
    }
    arguments = _arguments(entities)
    assert arguments["namespace"].kwargs["default_value"] == ""
    for node in nodes.values():
        assert node["namespace"].kind == "LaunchConfiguration" and node["namespace"].args == (
            "namespace",
        )


@pytest.mark.parametrize("name", ["learner", "demo"])
def test_every_launch_configuration_is_declared(launch_stand_ins, name):
    entities = _generate(name)
    declared = set(_arguments(entities))
    used = {r.args[0] for r in launch_stand_ins if r.kind == "LaunchConfiguration"}
    assert used and used <= declared, f"used but not declared: {used - declared}"
    for argument in _arguments(entities).values():
        assert "default_value" in argument.kwargs, f"{argument.args[0]} has no default"


@pytest.mark.parametrize("name", ["learner", "demo"])
def test_parameters_files_are_the_installed_config(launch_stand_ins, name):
    setup = (REPO / "setup.py").read_text()
    assert '("share/" + package_name + "/config", glob("config/*.yaml"))' in setup
    for node in _nodes(_generate(name)).values():
        first = node["parameters"][0]
        if isinstance(first, str):
            path = Path(first)
        elif first.kind == "PathJoinSubstitution":
            share, *rest = first.args[0]
            assert share.kind == "FindPackageShare" and share.args == (PACKAGE,)
            path = Path(*rest)
        else:  # learner.launch.py: LaunchConfiguration("params_file"), whose default is checked above
            continue
        assert path.parts[-2] == "config" and (REPO / "config" / path.name).is_file()


def test_setup_installs_the_executables_the_launch_files_run():
    setup = (REPO / "setup.py").read_text()
    for executable in ("learner", "operator_sim"):
        assert f"{executable} = feedback_irl_ros." in setup
