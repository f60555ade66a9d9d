"""The constraints model: ADMM for MaxEnt IRL with preference, star-rating and oracle constraints.

The paper's method (section III-B).

Problem (with the scaled rows of :mod:`.system`)::

    minimize_{theta, eta}  G(theta) + l2/2 |theta|^2
    subject to             h_i(theta, eta) <= 0   (preferences, star ratings)
                           h_i(theta)      == 0   (oracle values)

Each iteration

1. **theta-step**: a quasi-Newton minimisation of the augmented Lagrangian
   ``A(theta) = G + l2/2 |theta|^2 + sum_i psi(h_i; lam_i)``, warm-started from the
   previous theta.  The penalty part is piecewise quadratic and its curvature is
   known exactly at every point, so the model is that exact curvature (kept
   current as rows enter and leave their quadratic region,
   :mod:`.penalty_model`) plus L-BFGS pairs of the MaxEnt part only, which stay
   valid across multiplier, penalty and feedback changes; each line search starts
   from the minimiser of a 1-D model with the exact penalty kinks along the
   direction (:func:`.steps.step_length_model`).  With ``precondition=False``
   it is plain L-BFGS on ``A``;
2. **eta-step**: exact 1-D minimisation per reward level
   (:func:`.reward_levels.minimize_reward_level`);

   both steps evaluate only the rows that can carry a penalty near the iterate
   (exact safe screening, :mod:`.screening`), so late iterations touch the
   rows near activity rather than all stored feedback;
3. **multiplier update** ``lam <- clip(lam + rho h, lo, C)``: the paper's
   ``lam + rho g+`` with the clipped violations ``g+ = max(h, -lam/rho)``.

``psi(h; lam) = max_{mu in [lo, C]} mu h - (mu - lam)^2 / (2 rho)`` is the
Powell-Hestenes-Rockafellar term for ``C = inf``.  A finite multiplier cap ``C``
makes it grow linearly beyond the cap: the iteration then solves the *exact L1
penalty* problem ``G + l2/2|theta|^2 + C sum_i max(h_i, 0)`` (``C |h_i|`` for oracle
rows), whose multipliers are bounded by ``C``.  Items whose multipliers sit at the
cap are the conflicts an operator should look at.

Stopping uses KKT residuals with absolute and relative tolerances (infinity norms):

* primal ``r = |(lam_new - lam)/rho|`` (zero iff feasible and complementary);
* dual   ``d = |grad G + l2 theta + A^T lam_new|`` (stationarity of the Lagrangian);

and ``rho`` adapts by residual balancing.  A call can be bounded by iterations or
wall-clock seconds; the returned :class:`SolverState` resumes it, also after
more feedback was appended (new constraints start at ``lam = 0``).

:class:`ConstraintSolver` keeps its workspace (the constraint rows in append
order with every per-row quantity, :mod:`.rows`) and its run between
calls: a call appends the new feedback, costs the new rows, and continues an
outer iteration that the previous call's deadline cut short
(:mod:`.solve`).  :func:`feedback_irl_ros.core.solvers.solve` is one call of a fresh
solver.

Modules, one idea each: :mod:`.system` (the reference constraint system),
:mod:`.rows` (the same rows grown call by call), :mod:`.reward_levels` (the exact
1-D eta-step), :mod:`.screening` (safe screening), :mod:`.penalty_model` (the
structured quasi-Newton model), :mod:`.workspace` (what a solver holds),
:mod:`.lagrangian` (the augmented Lagrangian with the eta-step nested),
:mod:`.steps` (one outer iteration's steps), :mod:`.run` (the iterate and the
loop's bookkeeping), :mod:`.solve` (the solver and its loop), :mod:`.report`
(the result).
"""

from .solve import ConstraintSolver
from .workspace import Workspace

__all__ = ["ConstraintSolver", "Workspace"]
