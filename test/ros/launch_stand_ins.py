"""Recording stand-ins for ``launch`` / ``launch_ros``, and a loader of launch files as ``ros2 launch`` loads them.

``launch`` and ``launch_ros`` are not on PyPI (a ROS 2 workspace has them from
apt), so a launch file's ``generate_launch_description()`` runs against the
modules :func:`install` puts into ``sys.modules``; each action and substitution
records its arguments.  Standard library only: ``test_launch_files.py`` also
runs this module in a Python that may import nothing else
(:func:`refuse_imports_beyond`), as apt's ``ros2`` would run a launch file.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import types
from typing import Any

#: The modules a launch file of the package may import besides the standard library.
LAUNCH_MODULES = (
    "launch",
    "launch.actions",
    "launch.substitutions",
    "launch_ros",
    "launch_ros.actions",
    "launch_ros.parameter_descriptions",
    "launch_ros.substitutions",
)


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


def stand_in_modules(registry: list) -> dict[str, types.ModuleType]:
    """The stand-in modules, each made object appended to ``registry``."""
    modules = {name: types.ModuleType(name) for name in LAUNCH_MODULES}
    modules["launch"].LaunchDescription = lambda entities: list(entities)
    modules["launch.actions"].DeclareLaunchArgument = _recorder("DeclareLaunchArgument", registry)
    modules["launch.substitutions"].LaunchConfiguration = _recorder(
        "LaunchConfiguration", registry
    )
    modules["launch.substitutions"].PathJoinSubstitution = _recorder(
        "PathJoinSubstitution", registry
    )
    modules["launch_ros.actions"].Node = _recorder("Node", registry)
    modules["launch_ros.parameter_descriptions"].ParameterValue = _recorder(
        "ParameterValue", registry
    )
    modules["launch_ros.substitutions"].FindPackageShare = _recorder("FindPackageShare", registry)
    return modules


def install(registry: list) -> None:
    """Put the stand-ins into ``sys.modules`` (for good: for a child process)."""
    sys.modules.update(stand_in_modules(registry))


def load(path: str) -> list:
    """``generate_launch_description()`` of the launch file at ``path``, loaded as ``ros2 launch`` does.

    launch's ``load_python_launch_file_as_module``: a ``SourceFileLoader`` for the
    path as given (``__file__`` is that path, not resolved).
    """
    loader = importlib.machinery.SourceFileLoader("launch_file_under_test", path)
    spec = importlib.util.spec_from_loader(loader.name, loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module.generate_launch_description()


def arguments(entities: list) -> dict[str, Recorded]:
    """The declared arguments by name."""
    return {e.args[0]: e for e in entities if getattr(e, "kind", "") == "DeclareLaunchArgument"}


def nodes(entities: list) -> dict[str, dict]:
    """The nodes' keyword arguments by executable."""
    return {e.kwargs["executable"]: e.kwargs for e in entities if getattr(e, "kind", "") == "Node"}


def show_args_default(argument: Recorded) -> str:
    """``ros2 launch --show-args``: a default is joined from its parts' descriptions."""
    default = argument.kwargs["default_value"]
    parts = default if isinstance(default, list) else [default]
    return " + ".join(f"'{p}'" if isinstance(p, str) else p.describe() for p in parts)


def summary(entities: list) -> dict:
    """What the tests compare, as JSON-friendly data: each argument's default and description."""
    return {
        "arguments": {
            name: {
                "default": argument.kwargs.get("default_value"),
                "shown": show_args_default(argument),
                "description": argument.kwargs.get("description"),
            }
            for name, argument in arguments(entities).items()
        },
        "nodes": sorted(nodes(entities)),
    }


class RefuseImports:
    """A meta-path finder that refuses every module outside the standard library and ``allowed``.

    Each refused name is kept in :attr:`refused`, so a launch file that caught the
    ``ImportError`` is caught all the same.
    """

    def __init__(self, allowed: set[str]) -> None:
        self.allowed = set(sys.stdlib_module_names) | set(allowed)
        self.refused: list[str] = []

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name.split(".")[0] not in self.allowed:
            self.refused.append(name)
            raise ImportError(f"refused by the test: {name} (not launch, launch_ros or stdlib)")
        return None


def refuse_imports_beyond(allowed: set[str]) -> RefuseImports:
    """Install :class:`RefuseImports` first on ``sys.meta_path``; the finder."""
    finder = RefuseImports(allowed)
    sys.meta_path.insert(0, finder)
    return finder
