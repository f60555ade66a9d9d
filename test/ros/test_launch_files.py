"""The launch files, built with recording stand-ins for ``launch`` / ``launch_ros`` (:mod:`launch_stand_ins`).

``launch`` and ``launch_ros`` are not on PyPI (a ROS 2 workspace has them from
apt), so ``generate_launch_description()`` runs against stand-in modules that
record every action and substitution.  What is checked is what ``ros2 launch``
would act on: the nodes (package, executable, name, namespace), the parameters
files, that every ``LaunchConfiguration`` is declared, and what
``ros2 launch --show-args`` prints as each argument's default (``describe()`` of
the default: a plain string prints as itself, a substitution as its class).

Apt's ``ros2`` runs a launch file with ``/usr/bin/python3``, which has launch,
launch_ros and the standard library but not the package or its pip
dependencies: each launch file is also loaded in a child Python started with
``-I -S`` (no site-packages, no ``PYTHONPATH``) behind an import hook that
refuses everything else, from the source tree and from install-space layouts
(copied and symlinked, as colcon's plain and ``--symlink-install`` builds), and
its arguments are compared with the node's parameter table.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import launch_stand_ins as stand_ins
import pytest
import yaml

from feedback_irl_ros.learner.parameters import PARAMETERS
from feedback_irl_ros.learner.startup import is_off

REPO = Path(__file__).resolve().parents[2]
PACKAGE = "feedback_irl_ros"
LAUNCH_FILES = ("learner", "demo")
#: The learner's parameters that learner.launch.py also takes as arguments.
LEARNER_OVERRIDES = ("mdp", "store_path", "record_path", "keyring")


@pytest.fixture
def made(monkeypatch) -> list:
    """The stand-ins in ``sys.modules`` (for this test only); the list of what the launch file made."""
    registry: list = []
    for name, module in stand_ins.stand_in_modules(registry).items():
        monkeypatch.setitem(sys.modules, name, module)
    return registry


def _generate(name: str) -> list:
    return stand_ins.load(str(REPO / "launch" / f"{name}.launch.py"))


def _layout(tmp_path: Path, mode: str) -> Path:
    """The directory of ``launch/`` and ``config/``: the source tree, or a share directory as colcon makes it."""
    if mode == "source":
        return REPO
    share = tmp_path / "install" / PACKAGE / "share" / PACKAGE
    for sub, pattern in (("launch", "*.launch.py"), ("config", "*.yaml")):
        (share / sub).mkdir(parents=True)
        for source in (REPO / sub).glob(pattern):
            if mode == "symlink":
                (share / sub / source.name).symlink_to(source)
            else:
                shutil.copyfile(source, share / sub / source.name)
    return share


_CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1])
import launch_stand_ins as stand_ins
registry = []
stand_ins.install(registry)
finder = stand_ins.refuse_imports_beyond({"launch", "launch_ros"})
try:
    entities = stand_ins.load(sys.argv[2])
    result = {"summary": stand_ins.summary(entities)}
except Exception as exc:
    result = {"error": f"{type(exc).__name__}: {exc}"}
result["refused"] = finder.refused
print(json.dumps(result))
"""


def _load_in_bare_python(path: Path) -> dict:
    """Load the launch file at ``path`` in ``python -I -S`` with only the stand-ins and the stdlib."""
    out = subprocess.run(
        [sys.executable, "-I", "-S", "-c", _CHILD, str(Path(__file__).parent), str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


# ----------------------------------------------------------------------------- a bare Python
@pytest.mark.parametrize("mode", ["source", "plain", "symlink"])
def test_learner_launch_loads_without_the_package_and_takes_the_table_defaults(tmp_path, mode):
    share = _layout(tmp_path, mode)
    result = _load_in_bare_python(share / "launch" / "learner.launch.py")
    assert result["refused"] == [] and "error" not in result, result
    arguments = result["summary"]["arguments"]
    assert set(arguments) == {"namespace", "params_file", *LEARNER_OVERRIDES}
    for name in LEARNER_OVERRIDES:
        assert arguments[name]["default"] == str(PARAMETERS[name].default), name
        assert arguments[name]["description"] == PARAMETERS[name].description, name
    # the config beside the launch file as it was found: in the install space, not resolved to the source
    params_file = share / "config" / "learner.yaml"
    assert arguments["params_file"]["default"] == str(params_file)
    assert arguments["params_file"]["shown"] == f"'{params_file}'"  # --show-args prints the path
    assert arguments["namespace"]["default"] == ""


@pytest.mark.parametrize("mode", ["source", "plain"])
def test_demo_launch_loads_without_the_package_and_agrees_with_the_tables(tmp_path, mode):
    share = _layout(tmp_path, mode)
    result = _load_in_bare_python(share / "launch" / "demo.launch.py")
    assert result["refused"] == [] and "error" not in result, result
    arguments = result["summary"]["arguments"]
    assert arguments["mdp"]["default"] == PARAMETERS["mdp"].default
    operator = yaml.safe_load((REPO / "config" / "operator_sim.yaml").read_text())["/**"]
    assert arguments["mdp"]["default"] == operator["ros__parameters"]["mdp"]
    assert arguments["seed"]["default"] == str(operator["ros__parameters"]["seed"])
    # the demo's own choices: nothing stored or recorded, a few wrong answers
    assert is_off(arguments["store_path"]["default"]) and is_off(
        arguments["record_path"]["default"]
    )
    assert 0 < float(arguments["contradiction_fraction"]["default"]) < 1
    assert result["summary"]["nodes"] == ["learner", "operator_sim"]


def test_the_bare_python_refuses_a_launch_file_that_imports_the_package(tmp_path):
    """The check above can fail: a launch file as it was (importing the parameter table) is caught."""
    launch = tmp_path / "old.launch.py"
    launch.write_text(
        "from launch import LaunchDescription\n"
        "try:\n"
        "    from feedback_irl_ros.learner.parameters import PARAMETERS\n"
        "except ImportError:\n"
        "    PARAMETERS = {}\n"
        "import numpy\n"
        "def generate_launch_description():\n"
        "    return LaunchDescription([])\n"
    )
    result = _load_in_bare_python(launch)
    assert result["refused"] == ["feedback_irl_ros", "numpy"]
    assert "numpy" in result["error"]


# ----------------------------------------------------------------------------- what ros2 launch acts on
def test_learner_launch_declares_the_node_and_its_arguments(made):
    entities = _generate("learner")
    nodes = stand_ins.nodes(entities)
    assert set(nodes) == {"learner"}
    learner = nodes["learner"]
    assert (learner["package"], learner["name"]) == (PACKAGE, "feedback_irl")
    assert learner["namespace"].kind == "LaunchConfiguration" and learner["namespace"].args == (
        "namespace",
    )
    arguments = stand_ins.arguments(entities)
    assert set(arguments) == {"namespace", "params_file", *LEARNER_OVERRIDES}
    assert all(a.kwargs.get("description") for a in arguments.values())
    params_file, overrides = learner["parameters"]
    assert params_file.kind == "LaunchConfiguration" and params_file.args == ("params_file",)
    # each argument overrides the parameter of its name, as a string (the node parses "default" / "none")
    assert set(overrides) == set(LEARNER_OVERRIDES)
    for name, value in overrides.items():
        assert value.kind == "ParameterValue" and value.kwargs == {"value_type": str}
        assert value.args[0].kind == "LaunchConfiguration" and value.args[0].args == (name,)


def test_learner_launch_shows_its_params_file_default_as_a_path(made):
    shown = stand_ins.show_args_default(stand_ins.arguments(_generate("learner"))["params_file"])
    assert shown == f"'{REPO / 'config' / 'learner.yaml'}'"  # not 'PathJoin(...)'


def test_demo_launch_puts_both_nodes_in_one_namespace(made):
    entities = _generate("demo")
    nodes = stand_ins.nodes(entities)
    assert set(nodes) == {"learner", "operator_sim"}
    assert {(n["package"], n["name"]) for n in nodes.values()} == {
        (PACKAGE, "feedback_irl"),
        (PACKAGE, "operator_sim"),
    }
    arguments = stand_ins.arguments(entities)
    assert arguments["namespace"].kwargs["default_value"] == ""
    for node in nodes.values():
        assert node["namespace"].kind == "LaunchConfiguration" and node["namespace"].args == (
            "namespace",
        )


@pytest.mark.parametrize("name", LAUNCH_FILES)
def test_every_launch_configuration_is_declared(made, name):
    entities = _generate(name)
    declared = set(stand_ins.arguments(entities))
    used = {r.args[0] for r in made if r.kind == "LaunchConfiguration"}
    assert used and used <= declared, f"used but not declared: {used - declared}"
    for argument in stand_ins.arguments(entities).values():
        assert "default_value" in argument.kwargs, f"{argument.args[0]} has no default"


@pytest.mark.parametrize("name", LAUNCH_FILES)
def test_parameters_files_are_the_installed_config(made, name):
    setup = (REPO / "setup.py").read_text()
    assert '("share/" + package_name + "/config", glob("config/*.yaml"))' in setup
    assert '("share/" + package_name + "/launch", glob("launch/*.launch.py"))' in setup
    for node in stand_ins.nodes(_generate(name)).values():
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
        assert f'"{executable} = feedback_irl_ros.nodes.executables:{executable}"' in setup
