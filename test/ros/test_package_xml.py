"""``package.xml`` declares only rosdep keys that exist for ROS 2 Jazzy, and every dependency has one path.

``rosdep install --from-paths src`` fails on the first key it cannot resolve,
so a key is declared only if it was found in ros/rosdistro.  A Python
dependency of ``setup.py`` either has such a key (rosdep installs it with apt)
or is in ``requirements.txt`` (pip, in the workspace's venv); never neither.
No network here: the keys were looked up by hand, where the comment says.
"""

from __future__ import annotations

import ast
import re
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

_DISTRIBUTION = "ros/rosdistro jazzy/distribution.yaml, repository {} (release {})"
_PYTHON_YAML = "ros/rosdistro rosdep/python.yaml, ubuntu: [{}]"
#: rosdep keys known to resolve on Ubuntu 24.04 for Jazzy, with where each was found (read in December 2026).
#: A key added to package.xml must be looked up and added here; a test fails until then.
JAZZY_KEYS: dict[str, str] = {
    "rclpy": _DISTRIBUTION.format("rclpy", "7.1.6-1"),
    "std_msgs": _DISTRIBUTION.format("common_interfaces", "5.3.6-1"),
    "std_srvs": _DISTRIBUTION.format("common_interfaces", "5.3.6-1"),
    "diagnostic_msgs": _DISTRIBUTION.format("common_interfaces", "5.3.6-1"),
    # looked up at ros/rosdistro 0006cdad667d: the repository's packages include both
    "rcl_interfaces": _DISTRIBUTION.format("rcl_interfaces", "2.0.3-1"),
    "builtin_interfaces": _DISTRIBUTION.format("rcl_interfaces", "2.0.3-1"),
    "launch": _DISTRIBUTION.format("launch", "3.4.9-1"),
    "launch_ros": _DISTRIBUTION.format("launch_ros", "0.26.10-1"),
    "ament_index_python": _DISTRIBUTION.format("ament_index", "1.8.1-1"),
    "python3-numpy": _PYTHON_YAML.format("python3-numpy"),
    "python3-scipy": _PYTHON_YAML.format("python3-scipy"),
    "python3-yaml": _PYTHON_YAML.format("python3-yaml"),
    "python3-matplotlib": _PYTHON_YAML.format("python3-matplotlib"),
    # looked up at ros/rosdistro 000730dc5f91; Ubuntu 24.04 ships 41.0.7, which has Ed25519
    "python3-cryptography": _PYTHON_YAML.format("python3-cryptography"),
    "python3-pytest": _PYTHON_YAML.format("python3-pytest"),
    "python3-pytest-timeout": _PYTHON_YAML.format("python3-pytest-timeout"),
}
#: Keys that must not come back, and why (checked in the same files).
NOT_USABLE: dict[str, str] = {
    "python3-referencing": "no such key in rosdep/python.yaml or base.yaml",
    "python3-threadpoolctl": "no such key in rosdep/python.yaml or base.yaml",
    "python3-jsonschema": "the key exists, but Ubuntu 24.04 ships 4.10.3-2ubuntu1; the validation needs >= 4.18",
}
#: The rosdep key that provides a PyPI distribution of setup.py, where there is one.
ROSDEP_FOR_PYPI = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "pyyaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
    "cryptography": "python3-cryptography",
    "pytest": "python3-pytest",
    "pytest-timeout": "python3-pytest-timeout",
}


def _depends() -> list[tuple[str, str]]:
    root = ET.parse(REPO / "package.xml").getroot()
    return [(el.tag, (el.text or "").strip()) for el in root if el.tag.endswith("depend")]


def _requirement_names(path: Path) -> set[str]:
    names = set()
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            names.add(re.split(r"[<>=!~\[; ]", line, maxsplit=1)[0].lower())
    return names


def _setup_requirements() -> dict[str, list[str]]:
    """``install_requires`` and ``extras_require`` of setup.py, read without running it."""
    tree = ast.parse((REPO / "setup.py").read_text(encoding="utf-8"))
    call = next(
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "setup"
    )
    keywords = {
        kw.arg: ast.literal_eval(kw.value)
        for kw in call.keywords
        if kw.arg in ("install_requires", "extras_require")
    }
    return {"install": keywords["install_requires"], **keywords["extras_require"]}


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower()


def test_package_xml_is_format_3_ament_python():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "feedback_irl_ros"
    assert root.find("export").findtext("build_type") == "ament_python"


def test_every_rosdep_key_exists_in_jazzy():
    depends = _depends()
    assert depends, "no dependencies parsed"
    unknown = [f"<{tag}>{key}</{tag}>" for tag, key in depends if key not in JAZZY_KEYS]
    assert not unknown, (
        "keys not known to exist in rosdistro Jazzy (look them up and add them to JAZZY_KEYS, "
        f"or install the dependency with pip via requirements.txt): {unknown}"
    )
    assert not [key for _, key in depends if key in NOT_USABLE]
    keys = [key for _, key in depends]
    assert len(keys) == len(set(keys)), "a key is declared twice"


def test_every_python_dependency_has_one_install_path():
    declared = {key for _, key in _depends()}
    pip_path = _requirement_names(REPO / "requirements.txt")
    test_pip_path = _requirement_names(REPO / "requirements-test.txt")
    requirements = _setup_requirements()
    for group in ("install", "plots", "test"):
        for requirement in requirements[group]:
            name = _name(requirement)
            via_rosdep = ROSDEP_FOR_PYPI.get(name) in declared
            via_pip = name in pip_path or (group == "test" and name in test_pip_path)
            assert via_rosdep != via_pip, (
                f"{group} dependency {name!r}: rosdep {via_rosdep}, pip {via_pip}; "
                "it needs exactly one way into a workspace"
            )
    assert not pip_path & set(ROSDEP_FOR_PYPI), (
        "requirements.txt repeats something rosdep installs"
    )


def test_requirements_txt_has_no_ros_packages():
    # in the workspace, ROS 2 comes from apt: the PyPI wheels are for the plain venv only (requirements-ros.txt)
    assert not [n for n in _requirement_names(REPO / "requirements.txt") if n.startswith("ros-")]
    assert all(
        n.startswith("ros-jazzy-") for n in _requirement_names(REPO / "requirements-ros.txt")
    )


def _imported_top_level_modules(paths: list[Path]) -> set[str]:
    names = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


#: Import names of the PyPI distributions of setup.py that differ from the distribution's name.
IMPORT_NAME = {"pyyaml": "yaml", "mcap-ros2-support": "mcap_ros2"}


def test_every_ros_package_the_code_imports_is_declared():
    import sys

    sources = [*(REPO / "feedback_irl_ros").rglob("*.py"), *(REPO / "launch").glob("*.py")]
    imported = _imported_top_level_modules(sources)
    pip = {
        IMPORT_NAME.get(_name(r), _name(r).replace("-", "_"))
        for group in _setup_requirements().values()
        for r in group
    }
    ros = imported - set(sys.stdlib_module_names) - pip - {"feedback_irl_ros"}
    assert {
        "rclpy",
        "std_msgs",
        "rcl_interfaces",
        "builtin_interfaces",
    } <= ros  # the scan sees them
    declared = {key for tag, key in _depends() if tag in ("depend", "exec_depend")}
    assert not ros - declared, f"imported but not in package.xml: {sorted(ros - declared)}"
