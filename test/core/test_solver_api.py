"""The one solver API: one default model, one dispatch, options per model, one status vocabulary."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers import (
    CONSTRAINTS_OPTIONS,
    DEFAULT_MODEL,
    ConstraintsInfo,
    ConstraintSolver,
    LikelihoodInfo,
    LikelihoodSolver,
    SolverSettings,
    SolveStatus,
    UnusedOptionWarning,
    make_solver,
    model_of,
    solve,
)
from feedback_irl_ros.learner.config import LearnerConfig
from feedback_irl_ros.learner.status import settings_json
from feedback_irl_ros.sim.feedback_items import SyntheticOperator
from feedback_irl_ros.sim.operator import true_reward


@pytest.fixture(scope="module")
def small():
    mdp = gridworld(4)
    op = SyntheticOperator(mdp, true_reward(mdp, 3), np.random.default_rng(0))
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(2, policy_for_reward(mdp, true_reward(mdp, 3))))
    fb.extend(op.preferences(20))
    fb.extend(op.star_ratings(10, max_stars=5)[0])
    return mdp, fb


def test_one_default_model_everywhere():
    assert DEFAULT_MODEL == "likelihood"
    assert SolverSettings().model == DEFAULT_MODEL
    assert model_of(None) == DEFAULT_MODEL
    assert LearnerConfig().settings.model == DEFAULT_MODEL
    assert isinstance(make_solver(gridworld(3)), LikelihoodSolver)
    assert isinstance(
        make_solver(gridworld(3), SolverSettings(model="constraints")), ConstraintSolver
    )


def test_a_result_keeps_each_models_own_figures_in_info(small):
    mdp, fb = small
    admm = solve(mdp, fb, SolverSettings(model="constraints"))
    posterior = solve(mdp, fb, SolverSettings(model="likelihood"))
    assert isinstance(admm.info, ConstraintsInfo) and isinstance(posterior.info, LikelihoodInfo)
    # the shortcuts read info, and a model's own quantity is not made up for the other model
    assert admm.rho == admm.info.rho > 0 and admm.dual_residual == admm.info.dual_residual
    assert posterior.gradient_reward == posterior.info.gradient_reward < 1.0
    for result, absent in (
        (posterior, "rho"),
        (posterior, "multipliers"),
        (admm, "gradient_noise"),
    ):
        with pytest.raises(
            AttributeError, match=f"{absent}: a result of the {result.model} model"
        ):
            getattr(result, absent)
    # what both may be asked: ADMM learns no noise, runs no chain and forms no posterior
    assert admm.noise == () and not admm.chain_converged and admm.posterior is None
    assert {n.kind for n in posterior.noise} >= {"preference", "star_rating"}


@pytest.mark.parametrize("model", ["likelihood", "constraints"])
def test_solve_is_one_call_of_the_models_solver(small, model):
    mdp, fb = small
    settings = SolverSettings(model=model)
    a = solve(mdp, fb, settings)
    b = make_solver(mdp, settings).solve(fb, settings=settings)
    assert a.model == b.model == model and a.status == b.status == SolveStatus.CONVERGED
    scale = max(1.0, float(np.abs(a.theta).max()))
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=10 * settings.eps_rel * scale)


def test_an_option_the_model_does_not_use_warns_by_name():
    with pytest.warns(UnusedOptionWarning, match=r"rho, multiplier_cap|multiplier_cap, rho"):
        SolverSettings(model="likelihood", rho=5.0, multiplier_cap=1.0)
    with pytest.warns(UnusedOptionWarning, match="screening"):
        SolverSettings(model="likelihood", screening=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SolverSettings(model="constraints", rho=5.0, multiplier_cap=1.0)  # its own options
        SolverSettings(model="likelihood", l2=0.01, eps_abs=1e-6, max_iterations=10)  # shared ones
    assert {
        "rho",
        "multiplier_cap",
    } <= CONSTRAINTS_OPTIONS and "eps_abs" not in CONSTRAINTS_OPTIONS


def test_node_parameters_pass_only_the_models_own_options():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        likelihood = LearnerConfig.solver_settings(
            l2=-1, rho=5.0, multiplier_cap=10.0, eps_abs=1e-4, eps_rel=1e-4, model="likelihood"
        )
    constraints = LearnerConfig.solver_settings(
        l2=-1, rho=5.0, multiplier_cap=10.0, eps_abs=1e-4, eps_rel=1e-4, model="constraints"
    )
    assert constraints.rho == 5.0 and constraints.multiplier_cap == 10.0
    assert "rho" not in settings_json(likelihood) and "multiplier_cap" not in settings_json(
        likelihood
    )
    assert settings_json(constraints)["rho"] == 5.0


@pytest.mark.parametrize("model", ["likelihood", "constraints"])
def test_a_stop_by_the_callback_is_its_own_resumable_status(small, model):
    mdp, fb = small
    settings = SolverSettings(model=model, eps_abs=1e-10, eps_rel=1e-10)  # not converged at once
    stopped = solve(mdp, fb, settings, callback=lambda *_: True)
    assert stopped.status == SolveStatus.STOPPED and stopped.resumable and not stopped.success
    assert np.isfinite(stopped.theta).all()
    resumed = solve(mdp, fb, settings, state=stopped.state, max_iterations=3)
    assert resumed.status != SolveStatus.STOPPED
    assert resumed.state.total_iterations == stopped.state.total_iterations + resumed.iterations


def test_every_status_has_a_resumable_answer():
    from feedback_irl_ros.core.solvers.types import SolveResult

    resumable = {
        status
        for status in SolveStatus
        if SolveResult.resumable.fget(type("R", (), {"status": status})())  # type: ignore[union-attr]
    }
    assert resumable == {
        SolveStatus.ITERATION_LIMIT,
        SolveStatus.TIME_LIMIT,
        SolveStatus.STALLED,
        SolveStatus.STOPPED,
    }
