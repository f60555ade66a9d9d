"""The likelihood model's problem: the feedback held, the layout of the variables, the starting points.

:class:`LikelihoodProblem` is the negative log posterior of one growing feedback
snapshot as a function of one flat vector.  It holds the feedback's rows
(zero-copy views), the source groups, the star levels and the layout; its
evaluation (:mod:`.objective`), curvature (:mod:`.curvature`), screen
(:mod:`.screening`), noise estimates (:mod:`.noise`) and report (:mod:`.report`)
are functions of it, reached through its methods.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, overload

import numpy as np
from scipy.special import logit

from ...feedback import FeedbackSet
from ...lbfgs import LBFGSMemory, minimize_lbfgs
from ...maxent import demonstration_nll, maxent_dual
from ...mdp import MDP
from ..types import NoiseEstimate
from . import curvature as _curvature
from . import noise as _noise
from . import objective as _objective
from . import report as _report
from . import screening as _screening
from . import sources as _sources
from .objective import Evaluation, TermsEvaluation
from .priors import DEMO_TRUSTED, NOISY_KINDS, ORACLE_FLOOR, demo_lapse_mode

__all__ = ["LikelihoodProblem"]


class _SourceGroups:
    """The source group of every item of one kind, kept up to date by appending.

    Groups are numbered in order of first appearance; messages without a source
    share the group ``""``.
    """

    def __init__(self) -> None:
        self._codes: dict[str, int] = {}
        self._index = np.zeros(64, dtype=np.int64)
        self.n = 0

    def sync(self, sources: list) -> int:
        """Append the groups of ``sources[self.n:]``; returns how many were appended."""
        new = sources[self.n :]
        if not new:
            return 0
        end = self.n + len(new)
        if end > self._index.size:
            grown = np.zeros(max(2 * self._index.size, end), dtype=np.int64)
            grown[: self.n] = self._index[: self.n]
            self._index = grown
        codes = self._codes
        # the distinct sources first, then one C-level lookup per item (a generator over 1,000,000
        # sources took 2.0 s, which a rebuild after a forget paid before its first step)
        lookup = {src: codes.setdefault(src or "", len(codes)) for src in dict.fromkeys(new)}
        self._index[self.n : end] = np.fromiter(
            map(lookup.__getitem__, new), dtype=np.int64, count=len(new)
        )
        self.n = end
        return len(new)

    @property
    def index(self) -> np.ndarray:
        """Group of every item, shape ``(n,)``."""
        return self._index[: self.n]

    @property
    def names(self) -> list[str]:
        """Group names, by group number."""
        return list(self._codes)


class LikelihoodProblem:
    """The negative log posterior of one feedback snapshot, as a function of one flat vector.

    Layout of ``x``: ``theta (K) | eta_0, log(eta_k - eta_{k-1}) (L-1) | (log beta, logit eps)
    per preference source | (log beta, logit eps) per star-rating source | log sigma per oracle
    source | (log beta, logit eps) per demonstrating source`` (of trajectory demonstrations: the
    rationality and the lapse rate of :func:`.objective.demonstration_terms`; the first source's
    ``beta`` is the reference, fixed at 1); :meth:`eta_of` gives the cut points.

    Parameters
    ----------
    mdp : MDP
    feedback : FeedbackSet
    l2 : float
        Prior precision of ``theta``.
    """

    def __init__(self, mdp: MDP, feedback: FeedbackSet, l2: float) -> None:
        self.mdp = mdp
        self.l2 = float(l2)
        self.n_features = mdp.n_features
        self.n_eval = 0
        #: The last curvature model built, which :mod:`.curvature` reuses near its point; None after
        #: the rows changed.
        self.curvature_model: _curvature.Curvature | None = None
        #: The current screen (:mod:`.screening` sets and reads it); None: every row is evaluated.
        self.screen: _screening.Screen | None = None
        #: Chunks of steps the optimizer goes on without a scale step (:func:`.optimize.minimize_posterior`).
        self.scale_pause = 0
        #: The caches of the latest warm-up phase, by what they depend on (:func:`.optimize._phase`).
        self.phase_caches: dict[tuple, tuple] = {}
        #: The last evaluation in each context: key -> (x, (trusted, screen), with terms, result).
        self._evaluated: dict[tuple, tuple] = {}
        #: Model the demonstrations' curvature by the policy's per-step feature covariance instead of
        #: their Fisher information (:func:`.curvature.gauss_newton`): cheap, and too stiff where
        #: demonstrations are few, which the warm-up phases do not mind (they only find the basin,
        #: their steps held by the walls of confident answers).
        self.rough_demonstrations = False
        #: The trusted preferences and ratings (a mask over each kind's rows), or None: a trusted
        #: answer has no lapse term (plain Bradley-Terry and ordered logit), and a screen never
        #: freezes it on the wrong side of its decision (its loss grows there).  Set, with the
        #: error rates held, for one phase of a warm call that its new answers surprised
        #: (:func:`.optimize.trusting_answers_first`).
        self.trusted: dict[str, np.ndarray] | None = None
        #: The :attr:`FeedbackSet.generation` of the items held: another one (a removal) rebuilds.
        self.generation = feedback.generation
        self._reset()
        self.sync(feedback)

    def _reset(self) -> None:
        k = self.n_features
        self.visits = np.zeros((self.mdp.horizon, self.mdp.n_states, self.mdp.n_actions))
        self._demo_lists = 0  # demonstrations with steps counted into ``visits``
        #: Every demonstrated step with an action as a flat index into ``visits``, and the trajectory
        #: demonstration it belongs to (the per-demonstration lapse mixture, :mod:`.objective`).
        self._demo_flat = np.zeros(0, dtype=np.int64)
        self._demo_owner = np.zeros(0, dtype=np.int64)
        #: Each trajectory demonstration's log-likelihood under a uniform policy, ``-n_i log A``,
        #: and its row among the demonstrations (conflicts name it by that row).
        self._demo_uniform = np.zeros(0)
        self._demo_rows = np.zeros(0, dtype=np.int64)
        self._demo_groups = _SourceGroups()
        #: Each demonstrating source's evidence for a reward of its own (:mod:`.sources`), by source
        #: number, recomputed when the source's demonstrations change.
        self._own_rewards: dict[int, _sources.OwnReward] = {}
        #: The demonstrations' curvature block (:func:`.curvature.gauss_newton` reuses it near its theta).
        self.demonstration_block: _curvature.DemonstrationBlock | None = None
        self._groups = {kind: _SourceGroups() for kind in NOISY_KINDS}
        self.levels = np.zeros(0)
        self._star_level = np.zeros(0, dtype=np.int64)
        self._oracle_square_sum = 0.0
        self._held = {kind: 0 for kind in ("demonstration", "preference", "star_rating", "oracle")}
        self.count_phi_hat = np.zeros(k)

    def sync(self, feedback: FeedbackSet) -> tuple[int, bool]:
        """Take in the items of ``feedback`` beyond those held, in time proportional to them.

        ``feedback`` only grows between calls (the node's snapshots, a benchmark's
        set); a set with fewer items of some kind than held is not an extension of
        it and rebuilds everything.  The rows themselves are never copied: the
        problem works on the feedback set's own rows (zero-copy CSR views).

        Returns
        -------
        appended : int
            Items taken in.
        rebuilt : bool
            Whether everything was rebuilt.
        """
        counts = feedback.counts_by_kind()
        held_rows = (self._held["preference"], self._held["star_rating"])
        rebuilt = (
            any(counts[kind] < held for kind, held in self._held.items())
            or len(feedback.demo_steps) < self._demo_lists
            or feedback.generation
            != self.generation  # items were forgotten: nothing held is a prefix
        )
        if rebuilt:
            self._reset()
            self.trusted = None  # a mask over rows that are gone
        appended = sum(counts.values()) - sum(self._held.values())
        mdp, k = self.mdp, self.n_features
        # demonstrations: (t, s, a) counts of those given as trajectories, the dual for count-only ones
        if len(feedback.demo_steps) > self._demo_lists:
            new_lists = feedback.demo_steps[self._demo_lists :]
            steps = np.concatenate(new_lists)
            owner = np.repeat(
                np.arange(self._demo_lists, len(feedback.demo_steps)), [len(s) for s in new_lists]
            )
            keep = (
                (steps[:, 0] < mdp.horizon)
                & (steps[:, 1] < mdp.n_states)
                & (steps[:, 2] >= 0)
                & (steps[:, 2] < mdp.n_actions)
            )  # a = -1: an omitted final action, nothing to explain
            steps, owner = steps[keep], owner[keep]
            flat = np.ravel_multi_index((steps[:, 0], steps[:, 1], steps[:, 2]), self.visits.shape)
            self.visits += np.bincount(flat, minlength=self.visits.size).reshape(self.visits.shape)
            self._demo_flat = np.concatenate([self._demo_flat, flat.astype(np.int64)])
            self._demo_owner = np.concatenate([self._demo_owner, owner.astype(np.int64)])
            n_new = len(new_lists)
            kept = np.bincount(owner - self._demo_lists, minlength=n_new)
            self._demo_uniform = np.concatenate(
                [self._demo_uniform, -kept * np.log(float(mdp.n_actions))]
            )
            items = getattr(feedback, "demo_step_items", [])
            rows = (
                np.asarray(items[self._demo_lists :], dtype=np.int64)
                if len(items) == len(feedback.demo_steps)
                else np.arange(self._demo_lists, len(feedback.demo_steps))
            )
            self._demo_rows = np.concatenate([self._demo_rows, rows])
            sources = feedback.sources["demonstration"]
            self._demo_groups.sync(
                [None] * self._demo_lists
                + [sources[r] if r < len(sources) else None for r in rows.tolist()]
            )
            self._demo_lists = len(feedback.demo_steps)
        self.n_trajectory_demos = self._demo_lists
        self.demo_flat, self.demo_owner = self._demo_flat, self._demo_owner
        self.demo_uniform, self.demo_rows = self._demo_uniform, self._demo_rows
        self.demo_group, self.demo_sources = self._demo_groups.index, self._demo_groups.names
        self.n_count_demos = feedback.n_count_demonstrations
        self.count_phi_hat = (
            feedback.count_demo_sum / self.n_count_demos if self.n_count_demos else np.zeros(k)
        )
        self.n_demonstrations = feedback.n_demonstrations
        observed = mdp.feature_matrix.T @ (
            self.visits.sum(axis=(0, 2))
            if mdp.state_only_features
            else self.visits.sum(axis=0).ravel()
        )
        self.demo_scale = max(
            float(np.abs(observed).max(initial=0.0)),
            self.n_count_demos * float(np.abs(self.count_phi_hat).max(initial=0.0)),
        )
        # preferences: rows phi(preferred) - phi(rejected)
        self.pref = feedback.preferences.matrix()
        self.pref_norms = feedback.preferences.norms
        # star ratings: rows phi, the level of each among the non-empty levels (all of them again only
        # when a new level appears, at most once per distinct star value)
        self.star = feedback.star_ratings.matrix()
        self.star_norms = feedback.star_ratings.norms
        stars = feedback.star_ratings.values
        new_stars = stars[self._held["star_rating"] :]
        if new_stars.size and not np.isin(new_stars, self.levels).all():
            self.levels = np.unique(stars)
            self._star_level = np.searchsorted(self.levels, stars).astype(np.int64)
        elif new_stars.size:
            self._star_level = np.concatenate(
                [self._star_level, np.searchsorted(self.levels, new_stars)]
            )
        self.star_level = self._star_level
        self.n_levels = int(self.levels.size)
        # oracle values
        self.oracle = feedback.oracle.matrix()
        self.oracle_values = feedback.oracle.values
        new_values = self.oracle_values[self._held["oracle"] :]
        self._oracle_square_sum += float(new_values @ new_values)
        rms = (
            np.sqrt(self._oracle_square_sum / self.oracle_values.size)
            if self.oracle_values.size
            else 0.0
        )
        self.oracle_floor = max(ORACLE_FLOOR * rms if self.oracle_values.size else 1.0, 1e-6)
        for kind in NOISY_KINDS:
            self._groups[kind].sync(feedback.sources[kind])
        self.pref_group, self.pref_sources = (
            self._groups["preference"].index,
            self._groups["preference"].names,
        )
        self.star_group, self.star_sources = (
            self._groups["star_rating"].index,
            self._groups["star_rating"].names,
        )
        self.oracle_group, self.oracle_sources = (
            self._groups["oracle"].index,
            self._groups["oracle"].names,
        )
        self._held = dict(counts)
        self.generation = feedback.generation
        self._layout()
        if rebuilt:
            self.screen = None
        elif appended:  # the new rows join the screen's working rows
            _screening.extend_screen(self, *held_rows)
        if appended or rebuilt:
            self._evaluated = {}
            self.phase_caches = {}
        if rebuilt:
            self.curvature_model = None
        return appended, rebuilt

    def _layout(self) -> None:
        """The slices of ``x`` and the fixed reference rationality, for the items held now."""
        k = self.n_features
        self.n_eta = max(self.n_levels - 1, 0) if self.star.shape[0] else 0
        gp, gs, go = len(self.pref_sources), len(self.star_sources), len(self.oracle_sources)
        self.sl_theta = slice(0, k)
        self.sl_eta = slice(k, k + self.n_eta)
        start = k + self.n_eta
        self.sl_pref = slice(start, start + 2 * gp)
        self.sl_star = slice(self.sl_pref.stop, self.sl_pref.stop + 2 * gs)
        self.sl_oracle = slice(self.sl_star.stop, self.sl_star.stop + go)
        self.sl_demo = slice(self.sl_oracle.stop, self.sl_oracle.stop + 2 * len(self.demo_sources))
        self.size = self.sl_demo.stop
        # the reference rationality: without demonstrations and oracle values the scale of theta is
        # not identified separately from the rationalities, so one is fixed at 1
        self.fixed = np.zeros(self.size, dtype=bool)
        if self.demo_sources:  # the first demonstrating source is the demonstrator: temperature 1
            self.fixed[self.sl_demo.start] = True
        #: The largest lapse rate of a demonstrating source (:func:`.objective.demo_lapse_rates`).
        n = self.n_trajectory_demos
        self.demo_lapse_cap = max(0.0, 1.0 - DEMO_TRUSTED / n) if n else 0.0
        if self.demo_lapse_cap == 0.0:  # every demonstration is trusted: no lapse rate to learn
            self.fixed[self.sl_demo.start + 1 : self.sl_demo.stop : 2] = True
        if self.n_demonstrations == 0 and self.oracle.shape[0] == 0:
            if gp:
                self.fixed[self.sl_pref.start] = True
            elif gs and self.n_eta:
                self.fixed[self.sl_star.start] = True

    # ------------------------------------------------------------------ layout
    @property
    def n_items(self) -> int:
        """Items that enter the likelihood."""
        return (
            self.n_demonstrations + self.pref.shape[0] + self.star.shape[0] + self.oracle.shape[0]
        )

    def initial(self) -> np.ndarray:
        """A cold start: ``theta = 0``, cut points at the logits of the cumulative level frequencies."""
        x = np.zeros(self.size)
        if self.n_eta:
            counts = np.bincount(self.star_level, minlength=self.n_levels).astype(float)
            cum = np.cumsum(counts)[:-1] / counts.sum()
            self.with_eta(x, logit(np.clip(cum, 1e-6, 1 - 1e-6)))
        eps0 = logit(0.05)
        x[self.sl_pref][1::2] = eps0
        x[self.sl_star][1::2] = eps0
        if self.oracle.shape[0]:
            rms = np.sqrt(
                np.bincount(self.oracle_group, weights=self.oracle_values**2)
                / np.bincount(self.oracle_group)
            )
            x[self.sl_oracle] = np.log(np.maximum(rms, self.oracle_floor))
        x[self.sl_demo][1::2] = logit(demo_lapse_mode(self.demo_counts()))
        return x

    def demo_counts(self) -> np.ndarray:
        """Trajectory demonstrations per demonstrating source."""
        return np.bincount(self.demo_group, minlength=len(self.demo_sources)).astype(float)

    def source_branches(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per demonstrating source, ``(log prior + log Z_g, log prior - d_g)`` of its two branches
        (:mod:`.sources`): the other reward's, and the shared reward's offset to its plug-in
        likelihood; NaN for the first source (the reference, always the operator's).  None with one
        demonstrating source."""
        n_src = len(self.demo_sources)
        if n_src < 2 or not self.n_trajectory_demos:
            return None
        counts = self.demo_counts()
        other = np.full(n_src, np.nan)
        shared = np.full(n_src, np.nan)
        rho = _sources.OTHER_REWARD_PRIOR
        for g in range(1, n_src):
            held = self._own_rewards.get(g)
            if (
                held is None
                or held.n_demonstrations != int(counts[g])
                or held.l2 != self.l2
                or held.theta.size != self.n_features
            ):
                steps = self.demo_group[self.demo_owner] == g
                visits = (
                    np.bincount(self.demo_flat[steps], minlength=self.visits.size)
                    .reshape(self.visits.shape)
                    .astype(float)
                )
                held = _sources.own_reward(
                    self.mdp, visits, self.l2, int(counts[g]), None if held is None else held.theta
                )
                self._own_rewards[g] = held
            other[g] = np.log(rho) + held.log_evidence
            shared[g] = np.log1p(-rho) - held.dof
        return other, shared

    def cold(
        self,
        memory: LBFGSMemory,
        should_stop: Callable[[], bool],
        tolerance: float = 1e-2,
        *,
        reference_only: bool = False,
    ) -> np.ndarray:
        """A cold start at the demonstrations' own scale.

        ``theta`` minimises the demonstrations' negative log-likelihood and the prior
        alone (to a loose relative ``tolerance``); the cut points sit at the quantiles
        of the rated segments' rewards under it that match the level frequencies.
        Starting from ``theta = 0`` instead, every quasi-Newton method tried took most
        of its steps growing ``theta`` to its scale, along which the likelihood is far
        from quadratic (16x16, 2,500 + 2,500 items: 500+ steps).  ``reference_only``: the
        trajectory demonstrations of the first source alone (the other basin of the sources'
        mixture, :mod:`.sources`: the other sources' rewards their own).
        """
        x = self.initial()
        k = self.n_features
        visits: np.ndarray = self.visits
        if reference_only and self.n_trajectory_demos:
            steps = self.demo_group[self.demo_owner] == 0
            visits = (
                np.bincount(self.demo_flat[steps], minlength=self.visits.size)
                .reshape(self.visits.shape)
                .astype(float)
            )
        if self.n_demonstrations:

            def demos(theta: np.ndarray) -> tuple[float, np.ndarray]:
                value, grad = 0.5 * self.l2 * float(theta @ theta), self.l2 * theta
                if self.n_trajectory_demos:
                    v, g = demonstration_nll(self.mdp, theta, visits)
                    value, grad = value + v, grad + g
                if self.n_count_demos:
                    v, g = maxent_dual(self.mdp, theta, self.count_phi_hat)
                    value, grad = value + self.n_count_demos * v, grad + self.n_count_demos * g
                self.n_eval += 1
                return value, grad

            gtol = tolerance * max(self.demo_scale, 1.0)
            out = minimize_lbfgs(
                demos, np.zeros(k), memory, gtol=gtol, max_iterations=500, should_stop=should_stop
            )
            memory.clear()  # pairs of the demonstrations alone, in a different space
            if np.all(np.isfinite(out.x)):
                x[self.sl_theta] = out.x
        if self.n_eta:
            r = self.star @ x[self.sl_theta]
            if np.ptp(r) > 0:
                counts = np.bincount(self.star_level, minlength=self.n_levels).astype(float)
                cuts = np.quantile(r, np.cumsum(counts)[:-1] / counts.sum())
                if np.all(np.diff(cuts) > 0):
                    self.with_eta(x, cuts)
        return x

    def warm(
        self,
        theta: np.ndarray,
        eta: np.ndarray,
        levels: np.ndarray,
        noise: dict[str, tuple[list[str], np.ndarray]],
        point: np.ndarray | None = None,
    ) -> np.ndarray:
        """A start from a previous solution, lined up with this snapshot's levels and sources.

        Cut points between levels that were both present before keep their value;
        new ones are interpolated (by star value) between their neighbours.  Noise
        parameters are matched by source name; a new source starts at the prior.
        ``point``: the solution's own vector of variables, taken as it is where the layout has
        not changed (the cut points' variables rebuilt from the cut points differ in the last
        bits, and a call that goes on where the last one stopped then misses its evaluation).
        """
        if (
            point is not None
            and point.shape == (self.size,)
            and np.array_equal(levels, self.levels)
            and all(
                list(noise.get(kind, ([], None))[0]) == list(names)
                for kind, names in (
                    ("preference", self.pref_sources),
                    ("star_rating", self.star_sources),
                    ("oracle", self.oracle_sources),
                    ("demonstration", self.demo_sources),
                )
            )
        ):
            x = point.copy()
            self._held_at_start(x)
            return x
        x = self.initial()
        x[self.sl_theta] = theta
        if self.n_eta:
            old_mid = 0.5 * (levels[:-1] + levels[1:]) if levels.size > 1 else np.zeros(0)
            new_mid = 0.5 * (self.levels[:-1] + self.levels[1:])
            if old_mid.size and eta.size == old_mid.size and np.all(np.diff(eta) > 0):
                guess = np.interp(new_mid, old_mid, eta)
                # beyond the old range: keep the old spacing
                step = float(np.mean(np.diff(eta))) if eta.size > 1 else 1.0
                spacing = step / max(
                    float(np.mean(np.diff(old_mid))) if old_mid.size > 1 else 1.0, 1e-12
                )
                guess = np.where(
                    new_mid < old_mid[0], eta[0] - spacing * (old_mid[0] - new_mid), guess
                )
                guess = np.where(
                    new_mid > old_mid[-1], eta[-1] + spacing * (new_mid - old_mid[-1]), guess
                )
                if np.all(np.diff(guess) > 0):
                    self.with_eta(x, guess)
        for kind, sl, names, width in (
            ("preference", self.sl_pref, self.pref_sources, 2),
            ("star_rating", self.sl_star, self.star_sources, 2),
            ("oracle", self.sl_oracle, self.oracle_sources, 1),
            ("demonstration", self.sl_demo, self.demo_sources, 2),
        ):
            old_names, values = noise.get(kind, ([], np.zeros((0, width))))
            where = {n: i for i, n in enumerate(old_names)}
            block = x[sl].reshape(-1, width)
            for g, name in enumerate(names):
                if name in where and values.shape[1:] == (width,):
                    block[g] = values[where[name]]
            x[sl] = block.ravel()
        self._held_at_start(x)
        return x

    def _held_at_start(self, x: np.ndarray) -> None:
        """Put the held entries of a start ``x`` where they are held: a reference ``log beta`` at 0, a
        lapse rate not yet learned (too few demonstrations) at its prior's mode, where it starts
        once it is."""
        x[self.fixed] = 0.0
        held = self.fixed[self.sl_demo][1::2]
        if held.any():
            block = x[self.sl_demo]
            block[1::2][held] = logit(demo_lapse_mode(self.demo_counts()))[held]

    def eta_of(self, x: np.ndarray) -> np.ndarray:
        """The cut points of ``x``: ``eta_0`` and the logs of the gaps between consecutive cut points.

        The cut points are increasing by construction, so the ordered logit is defined
        everywhere and a level whose ratings the model calls random can let its band
        shrink towards zero width (a log-gap towards ``-inf``, where the gradient fades)
        instead of pressing against a boundary the solver cannot reach: with the cut
        points themselves as variables, 10 ratings over 10 levels on a 5x5 grid stalled
        the solver with two cut points 1e-4 apart.
        """
        u = x[self.sl_eta]
        if u.size == 0:
            return np.zeros(0)
        return u[0] + np.concatenate([[0.0], np.cumsum(np.exp(u[1:]))])

    def with_eta(self, x: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``x`` with its cut-point variables set from increasing cut points ``eta`` (in place; returned)."""
        eta = np.asarray(eta, dtype=np.float64)
        if eta.size:
            x[self.sl_eta] = np.concatenate([eta[:1], np.log(np.diff(eta))])
        return x

    def eta_jacobian(self, x: np.ndarray) -> np.ndarray:
        """``d eta / d (eta_0, log gaps)``: ones in the first column, ``exp(u_k)`` below the diagonal."""
        u = x[self.sl_eta]
        n = u.size
        jac = np.zeros((n, n))
        if n:
            jac[:, 0] = 1.0
            gaps = np.exp(u[1:])
            for col in range(1, n):
                jac[col:, col] = gaps[col - 1]
        return jac

    def noise_arrays(self, x: np.ndarray) -> dict[str, tuple[list[str], np.ndarray]]:
        """The noise parameters of ``x`` per kind: ``(source names, (G, 2) or (G, 1) array)``."""
        return {
            "preference": (list(self.pref_sources), x[self.sl_pref].reshape(-1, 2).copy()),
            "star_rating": (list(self.star_sources), x[self.sl_star].reshape(-1, 2).copy()),
            "oracle": (list(self.oracle_sources), x[self.sl_oracle].reshape(-1, 1).copy()),
            "demonstration": (list(self.demo_sources), x[self.sl_demo].reshape(-1, 2).copy()),
        }

    def caches(self) -> tuple:
        """The curvature model and the screen (:meth:`restore_caches`)."""
        return self.curvature_model, self.screen

    def restore_caches(self, caches: tuple | None) -> None:
        """Put back what :meth:`caches` returned (None: no model, no screen)."""
        self.curvature_model, self.screen = caches or (None, None)

    # ------------------------------------------------------------------ evaluation (other modules)
    @overload
    def evaluate(self, x: np.ndarray, *, terms: Literal[False] = ...) -> Evaluation: ...

    @overload
    def evaluate(self, x: np.ndarray, *, terms: Literal[True]) -> TermsEvaluation: ...

    @overload
    def evaluate(self, x: np.ndarray, *, terms: bool) -> Evaluation | TermsEvaluation: ...

    def evaluate(self, x: np.ndarray, *, terms: bool = False) -> Evaluation | TermsEvaluation:
        """Value and gradient of the negative log posterior at ``x``: :func:`.objective.evaluate`.

        The last evaluation is kept: asked again at the same point for the same problem (items,
        prior, held entries, trusted answers and screen), it is returned without a pass over the
        feedback.  A call ends where the next one starts, and its report evaluates there too
        (one pass over 1,000,000 items takes 0.35 s, more than a slice's budget).
        """
        key = (self.n_items, self.l2, self.fixed.tobytes(), id(self.trusted), id(self.screen))
        last = self._evaluated.get(key)
        if last is not None and terms <= last[2] and np.array_equal(last[0], x):
            out = last[3]
        else:
            out = _objective.evaluate(self, x, terms=terms)
            # one point per context (the phases' and the problem's own); the references keep the
            # trusted masks and the screen alive, so that their ids in the key stay theirs
            self._evaluated[key] = (x.copy(), (self.trusted, self.screen), terms, out)
            while len(self._evaluated) > 3:
                self._evaluated.pop(next(iter(self._evaluated)))
        if terms:
            assert isinstance(out, TermsEvaluation)
            return out._replace(gradient=out.gradient.copy())
        return Evaluation(out.value, out.gradient.copy())

    def curvature(self, x: np.ndarray) -> _curvature.Curvature:
        """The factored curvature model at ``x``: :func:`.curvature.curvature`."""
        return _curvature.curvature(self, x)

    def gauss_newton(self, x: np.ndarray) -> np.ndarray:
        """The Gauss-Newton curvature model at ``x``: :func:`.curvature.gauss_newton`."""
        return _curvature.gauss_newton(self, x)

    def rescreen(self, x: np.ndarray, radii: tuple[float, float, float] | None) -> None:
        """Screen the rows for the ball of ``radii`` around ``x``: :func:`.screening.rescreen`."""
        _screening.rescreen(self, x, radii)

    def _screen_at(self, x: np.ndarray) -> _screening.Screen | None:
        """The screen if ``x`` is in its ball, else None: :func:`.screening.screen_at`."""
        return _screening.screen_at(self, x)

    # ------------------------------------------------------------------ reporting (other modules)
    def noise_estimates(self, x: np.ndarray, *, build: bool = True) -> list[NoiseEstimate]:
        """Every source's noise at ``x``, with intervals: :func:`.noise.noise_estimates`."""
        return _noise.noise_estimates(self, x, build=build)

    def surprises(
        self, x: np.ndarray, terms: _objective.Terms | None = None, *, predictive: bool = True
    ) -> list[tuple[str, int, float, float]]:
        """Conflicts at ``x``, least probable first: :func:`.report.surprises`."""
        return _report.surprises(self, x, terms, predictive=predictive)

    def violations(self, theta: np.ndarray, eta: np.ndarray) -> dict[str, float]:
        """Largest violation of each kind's hard constraint: :func:`.report.violations`."""
        return _report.violations(self, theta, eta)
