"""One store per learner: default paths from the node's name, the old shared default, and the lock (no ROS).

The rule (docs/ros_interface.md, "Durability"): ``store_path: default`` is
``$XDG_DATA_HOME/feedback_irl_ros/<namespace>/<node name>/feedback.sqlite3``; the
shared default of earlier versions stays the store of ``/feedback_irl`` when it
exists; a store that another live learner holds is refused (exit status 2 in a
node process, ``test/ros/test_node_dds.py`` starts the real processes).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner.parameters import CONFIG_PARAMETERS, PARAMETERS
from feedback_irl_ros.learner.startup import (
    LEGACY_STORE_OWNER,
    StartupError,
    build_learner,
    resolve_store_path,
)


@pytest.fixture
def data(monkeypatch, tmp_path) -> Path:
    """``$XDG_DATA_HOME`` in ``tmp_path``; the package's data directory."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    return tmp_path / "feedback_irl_ros"


def _values() -> dict:
    values = {name: PARAMETERS[name].default for name in CONFIG_PARAMETERS}
    return {**values, "mdp": "gridworld:3", "solver_process": False}


def _store(path: Path) -> None:
    FeedbackStore(path, MDPSignature.from_mdp(gridworld(3))).close()


def test_two_namespaces_get_two_stores(data):
    r1 = resolve_store_path("default", "/r1/feedback_irl")
    r2 = resolve_store_path("default", "/r2/feedback_irl")
    assert r1.path == data / "r1" / "feedback_irl" / "feedback.sqlite3"
    assert r2.path == data / "r2" / "feedback_irl" / "feedback.sqlite3"
    assert (r1.note, r2.note) == (None, None)
    root = resolve_store_path("default", "/feedback_irl")
    assert root.path == data / "feedback_irl" / "feedback.sqlite3" and root.note is None
    # and they are two stores: an item in one is not in the other
    one, _ = build_learner(_values(), store=r1, owner="/r1/feedback_irl")
    two, _ = build_learner(_values(), store=r2, owner="/r2/feedback_irl")
    try:
        text = '{"segment": {"feature_counts": [1, 0, 0, 0, 0, 0, 0, 0, 0]}, "reward": 1.0}'
        assert one.ingest("oracle", [(text, 1)]).accepted == 1
        assert (one.n_items, two.n_items) == (1, 0)
    finally:
        one.close()
        two.close()


def test_a_second_learner_on_an_open_store_is_refused(data, tmp_path):
    location = resolve_store_path(str(tmp_path / "shared.sqlite3"))
    first, _ = build_learner(_values(), store=location, owner="/r1/feedback_irl")
    try:
        with pytest.raises(StartupError) as refused:
            build_learner(_values(), store=location, owner="/r2/feedback_irl")
        message = str(refused.value)
        assert message.startswith("refusing the feedback store: ")
        assert "in use by /r1/feedback_irl (pid " in message and "own store_path" in message
    finally:
        first.close()
    again, report = build_learner(_values(), store=location, owner="/r2/feedback_irl")
    again.close()
    assert report is not None


def test_the_old_shared_default_stays_the_store_of_the_root_learner(data):
    legacy = data / "feedback.sqlite3"
    _store(legacy)
    root = resolve_store_path("default", LEGACY_STORE_OWNER)
    assert root.path == legacy and not root.warn and str(legacy) in root.note
    other = resolve_store_path("default", "/r1/feedback_irl")
    assert other.path == data / "r1" / "feedback_irl" / "feedback.sqlite3"
    assert other.warn and str(legacy) in other.note and str(other.path) in other.note
    # once the root learner has a store of its own, that one is used and the old one is left alone
    _store(data / "feedback_irl" / "feedback.sqlite3")
    moved = resolve_store_path("default", LEGACY_STORE_OWNER)
    assert moved.path == data / "feedback_irl" / "feedback.sqlite3" and moved.note is None
    assert legacy.exists()


def test_a_path_or_none_ignores_the_node(data, tmp_path):
    assert resolve_store_path(str(tmp_path / "x.db"), "/r1/feedback_irl").path == tmp_path / "x.db"
    assert resolve_store_path("none", "/r1/feedback_irl").path is None
    with pytest.raises(StartupError, match="store_path"):
        resolve_store_path("default", "not/a/name")
