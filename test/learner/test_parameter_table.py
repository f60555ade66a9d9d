"""The one parameter table against config/learner.yaml, docs/parameters.md and the library defaults (no ROS)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from feedback_irl_ros.core.solvers import SolverSettings
from feedback_irl_ros.learner.parameter_docs import (
    TABLE_BEGIN,
    TABLE_END,
    format_default,
    render_yaml,
    replace_parameter_table,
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
    text = (REPO / "docs" / "parameters.md").read_text(encoding="utf-8")
    section = text[text.index(TABLE_BEGIN) : text.index(TABLE_END)]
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
    readme = (REPO / "docs" / "parameters.md").read_text(encoding="utf-8")
    assert replace_parameter_table(readme) == readme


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
    assert config.settings.model == "likelihood" and config.settings.multiplier_cap is None
    constraints = config_from_parameters(
        {**{k: PARAMETERS[k].default for k in CONFIG_PARAMETERS}, "model": "constraints"}
    )
    assert constraints.settings.multiplier_cap == 10.0 and constraints.settings.rho == library.rho
    # l2 = -1: the model's own default
    assert config.settings.l2 == SolverSettings(model=PARAMETERS["model"].default).l2


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"l2": -5.0}, "l2: must be -1 or in [0, 1e6]"),
        ({"l2": -0.5}, "l2: must be -1 or in [0, 1e6]"),
        ({"eps_abs": "fast"}, "eps_abs: must be a number"),
        ({"eps_abs": "nan"}, "eps_abs: must be a number"),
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
    assert check_parameter_changes({"l2": -1.0}, {}) is None  # the model's default
    assert check_parameter_changes({"l2": 0.0}, {}) is None
    assert check_parameter_changes({"eps_abs": "1e-4", "rho": "1e-3"}, {}) is None
    assert check_parameter_changes({"eps_abs": 0.0}, {"eps_rel": 1e-3}) is None
    assert check_parameter_changes({"eps_abs": 0.0}, {"eps_rel": 0.0}) is not None


def test_a_default_outside_its_range_is_refused():
    with pytest.raises(ValueError, match="default of x"):
        ParameterSpec("x", "double", 2.0, "a number", low=0.0, high=1.0)


def test_l2_description_range_and_check_agree():
    spec = PARAMETERS["l2"]
    assert spec.default == spec.special == -1.0 and "-1 = the model's default" in spec.description
    assert (spec.low, spec.high) == (0.0, 1e6) and spec.descriptor_bounds == (-1.0, 1e6)
    assert "-1" in spec.constraint_text and "[0, 1e6]" in spec.constraint_text
    accepted = [v for v in (-5.0, -1.0, -0.5, 0.0, 2, 1e6, 2e6) if spec.check(v) is None]
    assert accepted == [-1.0, 0.0, 2, 1e6]


@pytest.mark.parametrize(
    "value,expected",
    [
        (2, 2.0),  # what `ros2 param set ... solve_period 2` sends
        ("1e-4", 1e-4),  # what `ros2 param set ... eps_abs 1e-4` sends (YAML 1.1 reads it as text)
        ("1.0e4", 1e4),
        (" -2.5 ", -2.5),
        (".5", 0.5),
        (0.25, 0.25),
        ("abc", "abc"),
        ("nan", "nan"),
        ("inf", "inf"),
        ("1_000", "1_000"),
        (True, True),
    ],
)
def test_a_double_takes_integers_and_decimal_strings(value, expected):
    coerced = PARAMETERS["eps_abs"].coerce(value)
    assert coerced == expected and type(coerced) is type(expected)


def test_only_doubles_are_coerced():
    assert PARAMETERS["max_stars"].coerce(5.0) == 5.0 and PARAMETERS["max_stars"].check(5.0)
    assert PARAMETERS["model"].coerce("1") == "1"
    assert (
        PARAMETERS["max_stars"].coerce(5) == 5 and type(PARAMETERS["max_stars"].coerce(5)) is int
    )


def test_every_value_of_learner_yaml_is_a_json_scalar_too():
    """What the launch files rely on: they read the defaults with the standard library."""
    import json

    values = yaml.safe_load(_yaml_text())["/**"]["ros__parameters"]
    lines = [line for line in _yaml_text().splitlines() if re.fullmatch(r"    \w+: .*", line)]
    assert len(lines) == len(LEARNER_PARAMETERS)
    for line in lines:
        name, text = line.strip().split(": ", 1)
        assert json.loads(text) == values[name] and type(json.loads(text)) is type(values[name])


def test_the_readme_names_real_parameters_with_their_defaults():
    """The README's short table of main parameters names parameters that exist, at their defaults."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    table = text[text.index("Main parameters") :].split("\n\n")[1]
    rows = [line for line in table.splitlines() if line.startswith("| `")]
    assert len(rows) >= 4
    for line in rows:
        names_cell, default_cell = (c.strip() for c in line.split("|")[1:3])
        names = re.findall(r"`([a-z_]+)`", names_cell)
        assert names and all(name in PARAMETERS for name in names), line
        if len(names) == 1 and default_cell.startswith("`"):
            assert default_cell.strip("`") == format_default(PARAMETERS[names[0]].default), line
