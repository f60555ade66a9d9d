"""Saturation screening of the likelihood model: the rows far from their decision, frozen inside a ball.

A preference or rating whose linear predictor stays beyond :data:`SATURATION`
logits everywhere in a ball around the current point contributes a constant (per
source and side) to the log-likelihood and nothing to the gradient in ``theta``,
the cut points or the rationalities; :class:`Screen` keeps the working rows and
the counts of the frozen ones.  The optimizer screens again around every chunk of
steps (:func:`screen_radii`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = [
    "SATURATION",
    "SCREEN_FIRST_RADIUS",
    "SCREEN_MAX_SHARE",
    "SCREEN_MIN_ROWS",
    "Screen",
    "extend_screen",
    "rescreen",
    "screen_at",
    "screen_radii",
]

#: A preference or rating whose linear predictor stays beyond this many logits is frozen by the screen
#: (:class:`Screen`): its log-likelihood is then exact to ``exp(-35)`` = 6e-16 per row.
SATURATION = 35.0
#: Screening pays only past this many preferences and ratings (a full evaluation is cheap below).
SCREEN_MIN_ROWS = 20_000
#: No screen where more than this share of the rows would be working rows (:func:`rescreen`).
SCREEN_MAX_SHARE = 0.5
#: The first screen of a call covers this fraction of the current scale of each block.
SCREEN_FIRST_RADIUS = 1e-3


@dataclass
class Screen:
    """The rows that can matter in a ball around one point, and the frozen statistics of the others.

    A preference or rating whose linear predictor is beyond ``SATURATION`` logits for
    every point of the ball contributes ``log(1 - eps/2)`` or ``log(eps/2)`` (ratings:
    ``log(eps/L + 1 - eps)`` or ``log(eps/L)``) to the log-likelihood, to within
    ``exp(-SATURATION)`` per row, and nothing to the gradient in ``theta``, the cut
    points or the rationality: only its count per source and side is kept.

    Attributes
    ----------
    theta, eta, log_beta_pref, log_beta_star : ndarray
        The centre of the ball.
    radius_theta : float
        In the Euclidean norm of ``theta``.
    radius_eta : float
        In the largest change of a cut point (reward units).
    radius_log_beta : float
        In the largest change of a log-rationality.
    pref_rows, star_rows : ndarray
        The working rows (every other row is frozen).
    pref_frozen, star_frozen : (G, 2) ndarray
        Frozen rows per source: ``[:, 0]`` rational (saturated on the side of the
        answer), ``[:, 1]`` lapsed (the other side).
    pref_lapsed, star_lapsed : ndarray
        The frozen lapsed rows (for the conflict list).
    """

    theta: np.ndarray
    eta: np.ndarray
    log_beta_pref: np.ndarray
    log_beta_star: np.ndarray
    radius_theta: float
    radius_eta: float
    radius_log_beta: float
    pref_rows: np.ndarray
    star_rows: np.ndarray
    pref_frozen: np.ndarray
    star_frozen: np.ndarray
    pref_lapsed: np.ndarray
    star_lapsed: np.ndarray
    pref: Any = None
    star: Any = None

    def holds(
        self,
        theta: np.ndarray,
        eta: np.ndarray,
        log_beta_pref: np.ndarray,
        log_beta_star: np.ndarray,
    ) -> bool:
        """Whether the point is inside the ball."""
        if (
            theta.shape != self.theta.shape
            or eta.shape != self.eta.shape
            or log_beta_pref.shape != self.log_beta_pref.shape
            or log_beta_star.shape != self.log_beta_star.shape
        ):
            return False
        return bool(
            np.linalg.norm(theta - self.theta) <= self.radius_theta
            and np.abs(eta - self.eta).max(initial=0.0) <= self.radius_eta
            and np.abs(log_beta_pref - self.log_beta_pref).max(initial=0.0) <= self.radius_log_beta
            and np.abs(log_beta_star - self.log_beta_star).max(initial=0.0) <= self.radius_log_beta
        )


def rescreen(
    problem: LikelihoodProblem, x: np.ndarray, radii: tuple[float, float, float] | None
) -> None:
    """Screen the preferences and ratings for the ball of ``radii`` around ``x`` (None: no screen).

    ``radii`` = (``theta`` in the Euclidean norm, cut points in reward units,
    log-rationalities).  A preference ``z = beta theta.dphi`` moves by at most
    ``|dphi| r_theta`` in its margin and by the factor ``exp(r_beta)`` in its
    rationality inside the ball; a rating's distances to its cut points by at most
    ``|phi| r_theta + r_eta``.  Rows that stay saturated (:data:`SATURATION`) are
    frozen (:class:`Screen`).  Below :data:`SCREEN_MIN_ROWS` rows nothing is
    screened.  On consistent feedback few rows are near their decision (100,000
    preferences at 20x20: 1.4% within 35 logits), so an evaluation in the ball
    costs those.
    """
    n_rows = problem.pref.shape[0] + problem.star.shape[0]
    if radii is None or n_rows < SCREEN_MIN_ROWS:
        problem.screen = None
        return
    r_theta, r_eta, r_beta = (float(r) for r in radii)
    theta = x[problem.sl_theta]
    eta = problem.eta_of(x)
    qp = x[problem.sl_pref].reshape(-1, 2)
    qs = x[problem.sl_star].reshape(-1, 2)
    empty = np.zeros(0, dtype=np.int64)
    pref_rows, star_rows, pref_lapsed, star_lapsed = empty, empty, empty, empty
    pref_frozen, star_frozen = np.zeros((qp.shape[0], 2)), np.zeros((qs.shape[0], 2))
    if problem.pref.shape[0]:
        g = problem.pref_group
        margin = problem.pref @ theta
        reach = np.exp(qp[:, 0] - r_beta)[g] * (np.abs(margin) - problem.pref_norms * r_theta)
        saturated = reach >= SATURATION
        if problem.trusted is not None:  # no lapse term: the wrong side has no constant limit
            saturated &= (margin > 0) | ~problem.trusted["preference"]
        rational, lapsed = saturated & (margin > 0), saturated & (margin < 0)
        pref_rows = np.flatnonzero(~saturated)
        pref_lapsed = np.flatnonzero(lapsed)
        pref_frozen[:, 0] = np.bincount(g[rational], minlength=qp.shape[0])
        pref_frozen[:, 1] = np.bincount(g[lapsed], minlength=qp.shape[0])
    if problem.star.shape[0] and problem.n_eta:
        g = problem.star_group
        r = problem.star @ theta
        cuts = np.concatenate([[-np.inf], eta, [np.inf]])
        below = cuts[problem.star_level + 1] - r  # room to the cut above (inf at the top level)
        above = r - cuts[problem.star_level]  # room to the cut below (inf at the bottom level)
        slack = problem.star_norms * r_theta + r_eta
        bmin = np.exp(qs[:, 0] - r_beta)[g]
        with np.errstate(invalid="ignore"):
            inside = (bmin * (below - slack) >= SATURATION) & (
                bmin * (above - slack) >= SATURATION
            )
            outside = (bmin * (-below - slack) >= SATURATION) | (
                bmin * (-above - slack) >= SATURATION
            )
        if problem.trusted is not None:
            outside &= ~problem.trusted["star_rating"]
        saturated = inside | outside
        star_rows = np.flatnonzero(~saturated)
        star_lapsed = np.flatnonzero(outside)
        star_frozen[:, 0] = np.bincount(g[inside], minlength=qs.shape[0])
        star_frozen[:, 1] = np.bincount(g[outside], minlength=qs.shape[0])
    if pref_rows.size + star_rows.size > SCREEN_MAX_SHARE * n_rows:
        # most rows work: an evaluation over all of them costs at most twice one over the working
        # rows, and a screen would hold a copy of them (at a cold start over 1,000,000 items, all)
        problem.screen = None
        return
    problem.screen = Screen(
        theta.copy(),
        eta.copy(),
        qp[:, 0].copy(),
        qs[:, 0].copy(),
        r_theta,
        r_eta,
        r_beta,
        pref_rows,
        star_rows,
        pref_frozen,
        star_frozen,
        pref_lapsed,
        star_lapsed,
        problem.pref[pref_rows],
        problem.star[star_rows],
    )


def extend_screen(problem: LikelihoodProblem, held_pref: int, held_star: int) -> None:
    """Keep the screen over rows appended since it was made: they join its working rows.

    A working row is evaluated exactly wherever it is, so the screen stays valid in its
    ball with any rows added to them; only frozen rows need the ball.  A few new items per
    call would otherwise screen every row again at the next evaluation (at 1,000,000 items
    a pass of its own in every +1 slice).  A new source or star level changes the layout,
    and the screen then no longer holds anywhere (:meth:`Screen.holds`).
    """
    screen = problem.screen
    if screen is None:
        return
    pref_rows, pref = screen.pref_rows, screen.pref
    if problem.pref.shape[0] > held_pref:
        new = np.arange(held_pref, problem.pref.shape[0], dtype=pref_rows.dtype)
        pref_rows = np.concatenate([pref_rows, new])
        pref = sp.vstack([pref, problem.pref[held_pref:]], format="csr")
    star_rows, star = screen.star_rows, screen.star
    if problem.star.shape[0] > held_star and problem.n_eta:
        new = np.arange(held_star, problem.star.shape[0], dtype=star_rows.dtype)
        star_rows = np.concatenate([star_rows, new])
        star = sp.vstack([star, problem.star[held_star:]], format="csr")
    problem.screen = dataclasses.replace(
        screen, pref_rows=pref_rows, star_rows=star_rows, pref=pref, star=star
    )


def screen_at(problem: LikelihoodProblem, x: np.ndarray) -> Screen | None:
    """The screen if ``x`` is in its ball (then evaluations use its working rows), else None."""
    screen = problem.screen
    if screen is None:
        return None
    if screen.holds(
        x[problem.sl_theta], problem.eta_of(x), x[problem.sl_pref][0::2], x[problem.sl_star][0::2]
    ):
        return screen
    return None


def screen_radii(
    problem: LikelihoodProblem,
    x: np.ndarray,
    before: np.ndarray | None,
    previous: tuple[float, float, float] | None,
) -> tuple[float, float, float]:
    """Radii of the next screen around ``x``: twice the last chunk's motion (from ``before``), at least a
    small fraction of the current scale (the first screen of a call: that fraction alone)."""
    theta, eta = x[problem.sl_theta], problem.eta_of(x)
    log_beta = np.concatenate([x[problem.sl_pref][0::2], x[problem.sl_star][0::2]])
    floor = (
        SCREEN_FIRST_RADIUS * (1.0 + float(np.linalg.norm(theta))),
        SCREEN_FIRST_RADIUS * (1.0 + float(np.abs(eta).max(initial=0.0))),
        10.0 * SCREEN_FIRST_RADIUS,
    )
    if before is None or before.shape != x.shape:
        return floor
    moved = (
        float(np.linalg.norm(theta - before[problem.sl_theta])),
        float(np.abs(eta - problem.eta_of(before)).max(initial=0.0)),
        float(
            np.abs(
                log_beta
                - np.concatenate([before[problem.sl_pref][0::2], before[problem.sl_star][0::2]])
            ).max(initial=0.0)
        ),
    )
    return tuple(max(2.0 * m, f) for m, f in zip(moved, floor))  # type: ignore[return-value]
