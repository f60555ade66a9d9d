"""The one parameter table against config/learner.yaml, the README and the library defaults (no ROS)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from feedback_irl_ros.core.solvers import SolverSettings
from feedback_irl_ros.learner.parameter_docs import (
    README_BEGIN,
    README_END,
    format_default,
    render_yaml,
    replace_readme_table,
)
from feedback_irl_ros.learner.parameters import (
    CONFIG_PARAMETERS,
    LEARNER_PARAMETERS,
    NODE_TOLERANCE,
    PARAMETERS,
    ParameterSpec,
    check_parameter_changes,
    config_from_parameters,
)

REPO = Path(__file__).resolve().parents[2]
PYTHON_TYPE = {"string": str, "double": float, "integer": int, "bool": bool}


def _yaml_text() -> str:
    return (REPO / "config" / "learner.yaml").read_text(encoding="utf-8")


def test_learner_yaml_holds_every_default_of_the_table():
    values = yaml.safe_load(_yaml_text())["/**"]["ros__parameters"]
    assert list(values) == [spec.name for spec in LEARNER_PARAMETERS]
    for spec in LEARNER_PARAMETERS:
        value = values[spec.name]
        assert type(value) is PYTHON_TYPE[spec.type], spec.name  # 1.0e-4 is a double, not a string
        assert value == spec.default, spec.name


def test_learner_yaml_comments_are_the_descriptions():
    comments: list[str] = []
    described = {}
    for line in _yaml_text().splitlines():
        stripped = line.strip()
        if line.startswith("    # "):
            comments.append(stripped[2:])
        elif line.startswith("    ") and ":" in stripped:
            described[stripped.split(":", 1)[0]] = " ".join(comments)
            comments = []
    assert described == {spec.name: spec.description for spec in LEARNER_PARAMETERS}


def _readme_rows() -> dict[str, list[str]]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text[text.index(README_BEGIN) : text.index(README_END)]
    rows = {}
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows[cells[0].strip("`")] = cells
    return rows


def test_readme_parameter_table_matches_the_table():
    rows = _readme_rows()
    assert list(rows) == [spec.name for spec in LEARNER_PARAMETERS]
    for spec in LEARNER_PARAMETERS:
        _, type_name, default, _range, description = rows[spec.name]
        assert type_name == spec.type
        assert default.strip("`").strip('"') == format_default(spec.default), spec.name
        assert description == spec.description, spec.name
        assert ("read-only" in _range) == spec.read_only, spec.name


def test_generated_files_are_up_to_date():
    """What ``python scripts/gen_params.py --check`` checks."""
    assert _yaml_text() == render_yaml()
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert replace_readme_table(readme) == readme


def test_node_defaults_and_library_defaults():
    library = SolverSettings()
    assert PARAMETERS["rho"].default == library.rho
    # the node's tolerances are looser than the library's on purpose, and the table says so
    assert PARAMETERS["eps_abs"].default == PARAMETERS["eps_rel"].default == NODE_TOLERANCE == 1e-4
    assert library.eps_abs == library.eps_rel == 1e-5
    for name in ("eps_abs", "eps_rel"):
        assert "1e-5" in PARAMETERS[name].description
    assert library.multiplier_cap is None and PARAMETERS["multiplier_cap"].default == 10.0
    assert "SolverSettings" in PARAMETERS["multiplier_cap"].description
    config = config_from_parameters({k: PARAMETERS[k].default for k in CONFIG_PARAMETERS})
    assert config.settings.eps_abs == config.settings.eps_rel == 1e-4
    assert config.settings.multiplier_cap == 10.0 and config.settings.rho == library.rho
    # l2 = -1: the model's own default
    assert config.settings.l2 == SolverSettings(model=PARAMETERS["model"].default).l2


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"l2": -5.0}, "l2: must be in"),
        ({"l2": "abc"}, "number"),
        ({"max_stars": 0}, "max_stars"),
        ({"max_stars": 5.5}, "integer"),
        ({"model": "bayes"}, "model"),
        ({"solve_time_budget": float("nan")}, "solve_time_budget"),
        ({"eps_abs": 0.0, "eps_rel": 0.0}, "eps"),
        ({"solver_process": 1}, "boolean"),
    ],
)
def test_changes_outside_the_table_are_refused(changes, match):
    problem = check_parameter_changes(changes, {})
    assert problem is not None and match in problem


def test_changes_inside_the_table_pass():
    assert (
        check_parameter_changes({"l2": 2, "multiplier_cap": -1.0, "unknown": object()}, {}) is None
    )
    assert check_parameter_changes({"eps_abs": 0.0}, {"eps_rel": 1e-3}) is None
    assert check_parameter_changes({"eps_abs": 0.0}, {"eps_rel": 0.0}) is not None


def test_a_default_outside_its_range_is_refused():
    with pytest.raises(ValueError, match="default of x"):
        ParameterSpec("x", "double", 2.0, "a number", low=0.0, high=1.0)
