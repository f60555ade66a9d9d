"""The likelihood model: a MAP reward under explicit, learned operator noise.

The paper's method (:mod:`..constraints`) treats every preference, star rating and
oracle value as a hard linear constraint.  One contradiction then pulls the
reward to indifference, and zero-margin constraints carry no scale.  This module
is the second learning model (``SolverSettings(model="likelihood")``): every item
is an observation with a likelihood, and the learner finds the MAP estimate of
``theta``, the star-rating cut points ``eta`` and the operators' noise.

Noise model, one term per item (``r = theta . phi`` is a segment's reward)::

    demonstration  (1 - eps) prod_t pi^beta_t(a_t | s_t) + eps A^-n
                                                     causal MaxEnt trajectory likelihood, Boltzmann-rational
                                                     with the source's beta in the soft values of theta, or a
                                                     uniform walk (a lapse; :func:`.objective.demonstration_terms`);
                                                     count-only demonstrations: N G(theta)
    a source's     (1 - rho) e^-d_g prod_i p_i + rho Z_g   every demonstrating source after the first shares
    demonstrations                                   the reward, or has one of its own (Laplace evidence Z_g
                                                     of its demonstrations alone, rho = 0.1; :mod:`.sources`)
    preference     P(a > b) = eps/2 + (1 - eps) sigmoid(beta (r_a - r_b))
    star rating    P(y = k) = eps/L + (1 - eps) [sigmoid(beta (eta_k - r)) - sigmoid(beta (eta_{k-1} - r))]
                   (ordered logit over the L non-empty levels, cut points eta increasing)
    oracle value   v ~ Normal(r, sigma^2)
    prior          theta ~ Normal(0, I / l2)

``beta`` is a kind's *rationality* relative to the demonstrator (whose
temperature is 1: demonstrations fix the scale of ``theta``), ``eps`` its
*error rate* (the probability of a random answer, as imitation's
``noise_prob``) and ``sigma`` an oracle's noise.  Each ``(kind, source)`` pair has
its own.  They are estimated jointly with ``theta`` under weak priors::

    log beta ~ Normal(0, 0.5^2)    the operator is about as rational as the demonstrator
    eps      ~ Beta(2, 18)         errors are the exception (mode 5.6%)
    demonstrating sources: log beta ~ Normal(0, 1) relative to the first (beta = 1), and
    eps = max(0, 1 - 3 / N) e with e ~ Beta(2, 18) over N trajectory demonstrations: up to 3
    demonstrations are all trusted (docs/decisions/007-robust-demonstrations.md)
    sigma    one pseudo-residual of 1% of the oracle values' RMS
    bands    log(beta * gap between cut points) ~ Normal(log 4, 3^2)

Why these, measured on tuning seeds (8x8, 2 demonstrations, 2,000 preferences
with 20% flipped): a flat prior on ``log beta`` with the dual ``N G`` for the
demonstrations found, on 2 of 3 seeds, a mode that overfits the two
demonstrations (``|theta| = 819``) and declares 60-87% of the preferences random
(error 0.61-0.63, against 0.16 on the third seed).  The causal likelihood is
bounded, which removes that mode (errors 0.21-0.37, the error rate estimated at
0.36-0.37 against a true 0.40); with ``log beta ~ N(0, 0.5^2)`` preference data
also inform the scale of ``theta``, which the misprediction metric rewards
(clean preferences 0.19-0.26 -> 0.17).

Identifiability.  With demonstrations (or oracle values, which are in reward
units) every ``beta`` is identified.  Without either, only the products
``beta theta`` are: the first preference (else star-rating) source is then the
reference, its ``beta`` is fixed at 1, and the others are relative to it.  The
error rates are always identified.

The objective is smooth.  For fixed noise it is convex in ``(theta, eta)``
except for the lapse mixture (``eps > 0``) and the causal likelihood on
stochastic dynamics (measured: 1 violation of midpoint convexity in 200 random
segments at 8x8); it is minimised jointly with the noise by L-BFGS with a
persistent memory (:mod:`~feedback_irl_ros.core.lbfgs`), warm-started from the previous
solution and bounded like the constraints model.

Conflicts are the items whose observed answer the model finds surprising: the
posterior probability that the answer is a random error exceeds one half (for
oracle values: a two-sided tail probability below 1%).  They are ranked by the
probability of the observed answer, lowest first.

Modules, one idea each: :mod:`.priors` (the priors and constants),
:mod:`.problem` (the feedback held, the layout of the variables, the starting
points), :mod:`.objective` (value and gradient), :mod:`.curvature` (the
Gauss-Newton model), :mod:`.screening` (saturation screening), :mod:`.optimize`
(preconditioned L-BFGS and the lapse-free warm-up), :mod:`.noise` (the noise
estimates), :mod:`.report` (conflicts, violations), :mod:`.solve` (the solve
call and the solver object).
"""

from .optimize import minimize_posterior
from .priors import EPS_PRIOR, LOG_BETA_PRIOR_SD, ORACLE_FLOOR
from .problem import LikelihoodProblem
from .report import CONFLICT_POSTERIOR, ORACLE_CONFLICT_P
from .solve import LikelihoodSolver, solve_likelihood

__all__ = [
    "CONFLICT_POSTERIOR",
    "EPS_PRIOR",
    "LOG_BETA_PRIOR_SD",
    "ORACLE_CONFLICT_P",
    "ORACLE_FLOOR",
    "LikelihoodProblem",
    "LikelihoodSolver",
    "minimize_posterior",
    "solve_likelihood",
]
