"""Finite-horizon tabular MDP with linear reward features.

The MDP is the fixed world model the learner reasons about: transitions
``P[s, a, s']`` (held sparse as an ``(S*A, S)`` CSR matrix so that one Bellman
backup is one sparse mat-vec), features ``phi(s, a)`` (``K`` of them), an initial
state distribution and a horizon ``T`` that counts decision steps.

The return of a trajectory ``(s_1, a_1, ..., s_T, a_T)`` is
``sum_{t=1..T} theta . phi(s_t, a_t)`` with one stationary weight vector
``theta``.  A state-only feature matrix of shape ``(S, K)`` means
``phi(s, a) = phi(s)``.

File format (``.npz``, see :func:`save_mdp` / :func:`load_mdp`):

``transitions``
    dense ``(S, A, S)`` float array; *or* the sparse form with keys
    ``transitions_data``, ``transitions_indices``, ``transitions_indptr`` (CSR
    of shape ``(S*A, S)``, row ``s*A + a``) and ``transitions_shape = [S, A]``.
``features``
    ``(S, K)`` (state-only) or ``(S, A, K)`` (state-action) float array.
``initial``
    ``(S,)`` probability vector.
``horizon``
    scalar int ``T >= 1``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeAlias

import numpy as np
import scipy.sparse as sp

__all__ = ["MDP", "MDPValidationError", "load_mdp", "save_mdp"]

_ROW_SUM_TOL = 1e-8


class MDPValidationError(ValueError):
    """An MDP definition is inconsistent (shapes, probabilities, NaN, ...)."""


#: A transition array: dense, or a scipy sparse matrix or array.
ArrayLike: TypeAlias = np.ndarray | sp.spmatrix | sp.sparray


def _as_transition_csr(
    transitions: ArrayLike, n_states: int | None, n_actions: int | None
) -> tuple[sp.csr_matrix, int, int]:
    if sp.issparse(transitions):
        if n_states is None or n_actions is None:
            raise MDPValidationError("sparse transitions need n_states and n_actions")
        csr = sp.csr_matrix(transitions, dtype=np.float64)
        if csr.shape != (n_states * n_actions, n_states):
            raise MDPValidationError(
                f"transitions: sparse matrix must have shape (S*A, S) = ({n_states * n_actions}, {n_states}), "
                f"got {csr.shape}"
            )
        return csr, n_states, n_actions
    dense = np.asarray(transitions, dtype=np.float64)
    if dense.ndim != 3 or dense.shape[0] != dense.shape[2]:
        raise MDPValidationError(f"transitions: expected shape (S, A, S), got {dense.shape}")
    s, a, _ = dense.shape
    return sp.csr_matrix(dense.reshape(s * a, s)), s, a


@dataclass(frozen=True, eq=False)
class MDP:
    """A validated finite-horizon tabular MDP.

    Parameters
    ----------
    transitions : (S*A, S) scipy.sparse.csr_matrix
        Row ``s*A + a`` holds ``P(. | s, a)``.  Build from a dense ``(S, A, S)``
        array with :meth:`from_arrays`.
    features : (S, K) or (S, A, K) ndarray
        Reward features; ``(S, K)`` means state-only features.
    initial : (S,) ndarray
        Initial state distribution ``p_1``.
    horizon : int
        Number of decision steps ``T``.
    """

    transitions: sp.csr_matrix
    features: np.ndarray
    initial: np.ndarray
    horizon: int
    n_states: int = field(init=False)
    n_actions: int = field(init=False)

    def __post_init__(self) -> None:
        csr = self.transitions
        if not sp.issparse(csr):
            raise MDPValidationError(
                "transitions must be a sparse (S*A, S) matrix; use MDP.from_arrays"
            )
        n_states = csr.shape[1]
        if n_states == 0 or csr.shape[0] % n_states:
            raise MDPValidationError(f"transitions: shape {csr.shape} is not (S*A, S)")
        n_actions = csr.shape[0] // n_states
        object.__setattr__(self, "n_states", n_states)
        object.__setattr__(self, "n_actions", n_actions)
        csr = sp.csr_matrix(csr, dtype=np.float64)
        csr.sum_duplicates()
        csr.eliminate_zeros()
        object.__setattr__(self, "transitions", csr)
        if not np.all(np.isfinite(csr.data)):
            raise MDPValidationError("transitions: contain NaN or infinite values")
        if csr.data.size and csr.data.min() < 0:
            raise MDPValidationError("transitions: contain negative probabilities")
        sums = np.asarray(csr.sum(axis=1)).ravel()
        bad = np.flatnonzero(np.abs(sums - 1.0) > _ROW_SUM_TOL)
        if bad.size:
            s, a = divmod(int(bad[0]), n_actions)
            raise MDPValidationError(
                f"transitions: row P[s={s}, a={a}, :] sums to {sums[bad[0]]:.6g}, not 1 "
                f"({bad.size} such rows)"
            )

        feats = np.asarray(self.features, dtype=np.float64)
        if feats.ndim == 2:
            if feats.shape[0] != n_states:
                raise MDPValidationError(
                    f"features: expected (S={n_states}, K), got {feats.shape}"
                )
        elif feats.ndim == 3:
            if feats.shape[:2] != (n_states, n_actions):
                raise MDPValidationError(
                    f"features: expected (S={n_states}, A={n_actions}, K), got {feats.shape}"
                )
        else:
            raise MDPValidationError(
                f"features: expected (S, K) or (S, A, K), got shape {feats.shape}"
            )
        if feats.shape[-1] == 0:
            raise MDPValidationError("features: K must be at least 1")
        if not np.all(np.isfinite(feats)):
            raise MDPValidationError("features: contain NaN or infinite values")
        feats = np.ascontiguousarray(feats)
        feats.setflags(write=False)
        object.__setattr__(self, "features", feats)

        init = np.asarray(self.initial, dtype=np.float64).ravel()
        if init.shape != (n_states,):
            raise MDPValidationError(f"initial: expected shape ({n_states},), got {init.shape}")
        if not np.all(np.isfinite(init)) or init.min() < 0 or abs(init.sum() - 1.0) > _ROW_SUM_TOL:
            raise MDPValidationError("initial: must be a finite probability vector summing to 1")
        init.setflags(write=False)
        object.__setattr__(self, "initial", init)

        horizon = self.horizon
        if isinstance(horizon, np.ndarray):
            horizon = horizon.item()
        if (
            isinstance(horizon, float) and float(horizon).is_integer()
        ):  # (int has none before 3.12)
            horizon = int(horizon)
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
            raise MDPValidationError(f"horizon: must be an integer >= 1, got {self.horizon!r}")
        object.__setattr__(self, "horizon", int(horizon))

    # ------------------------------------------------------------------ build
    @classmethod
    def from_arrays(
        cls,
        transitions: ArrayLike,
        features: np.ndarray,
        initial: np.ndarray,
        horizon: int,
        *,
        n_states: int | None = None,
        n_actions: int | None = None,
    ) -> MDP:
        """Build from a dense ``(S, A, S)`` array (or an ``(S*A, S)`` sparse matrix)."""
        csr, _, _ = _as_transition_csr(transitions, n_states, n_actions)
        return cls(
            transitions=csr,
            features=np.asarray(features),
            initial=np.asarray(initial),
            horizon=horizon,
        )

    # ------------------------------------------------------------- properties
    @property
    def n_features(self) -> int:
        """Number of reward features ``K``."""
        return int(self.features.shape[-1])

    @property
    def state_only_features(self) -> bool:
        """True when ``phi(s, a) = phi(s)`` (features of shape ``(S, K)``)."""
        return self.features.ndim == 2

    @property
    def feature_matrix(self) -> np.ndarray:
        """Features as a 2-D matrix: ``(S, K)`` if state-only, else ``(S*A, K)``."""
        if self.state_only_features:
            return self.features
        return self.features.reshape(self.n_states * self.n_actions, self.n_features)

    def transition_matrix(self) -> np.ndarray:
        """Dense ``(S, A, S)`` copy of the transitions (small MDPs only)."""
        return self.transitions.toarray().reshape(self.n_states, self.n_actions, self.n_states)

    def signature(self) -> str:
        """A short content hash identifying this MDP (dimensions, dynamics, features)."""
        h = hashlib.sha256()
        h.update(
            np.array(
                [self.n_states, self.n_actions, self.n_features, self.horizon], np.int64
            ).tobytes()
        )
        for arr in (
            self.transitions.indptr,
            self.transitions.indices,
            self.transitions.data,
            self.features,
            self.initial,
        ):
            h.update(np.ascontiguousarray(arr).tobytes())
        return h.hexdigest()[:16]

    def reward(self, theta: np.ndarray) -> np.ndarray:
        """Reward table ``r[s, a] = theta . phi(s, a)`` of shape ``(S, A)``."""
        theta = np.asarray(theta, dtype=np.float64)
        r = self.feature_matrix @ theta
        if self.state_only_features:
            return np.broadcast_to(r[:, None], (self.n_states, self.n_actions))
        return r.reshape(self.n_states, self.n_actions)

    def duplicate_action_groups(self) -> np.ndarray:
        """Label actions that are indistinguishable in each state.

        Returns
        -------
        (S, A) int ndarray
            ``groups[s, a] == groups[s, b]`` iff actions ``a`` and ``b`` have
            identical (to 1e-12) transition rows in state ``s`` and identical features.
            Used by the misprediction metric: picking "stay" or "bump into the
            wall" in a corner is the same choice.  Computed once per MDP (read-only).
        """
        cached = self.__dict__.get("_duplicate_action_groups")
        if cached is not None:
            return cached
        dense_rows = self.transitions
        groups = np.empty((self.n_states, self.n_actions), dtype=np.int64)
        feats = None if self.state_only_features else self.features
        for s in range(self.n_states):
            rows = dense_rows[s * self.n_actions : (s + 1) * self.n_actions].toarray()
            if feats is not None:
                rows = np.hstack([rows, feats[s]])
            same = np.abs(rows[:, None, :] - rows[None, :, :]).max(axis=2) <= 1e-12
            labels: list[int] = []
            for a in range(self.n_actions):
                first = next((b for b in range(a) if same[a, b]), None)
                labels.append(a if first is None else labels[first])
            groups[s] = labels
        groups.setflags(write=False)
        object.__setattr__(self, "_duplicate_action_groups", groups)  # frozen: set once, here
        return groups


def save_mdp(mdp: MDP, path: str | Path, *, sparse: bool | None = None) -> None:
    """Write an MDP to ``.npz`` (sparse transition form when ``S*A*S`` is large)."""
    if sparse is None:
        sparse = mdp.n_states * mdp.n_actions * mdp.n_states > 2_000_000
    arrays: dict[str, np.ndarray] = {
        "features": np.asarray(mdp.features),
        "initial": np.asarray(mdp.initial),
        "horizon": np.asarray(mdp.horizon, dtype=np.int64),
    }
    if sparse:
        arrays.update(
            transitions_data=mdp.transitions.data,
            transitions_indices=mdp.transitions.indices,
            transitions_indptr=mdp.transitions.indptr,
            transitions_shape=np.array([mdp.n_states, mdp.n_actions], np.int64),
        )
    else:
        arrays["transitions"] = mdp.transition_matrix()
    # numpy's stubs type **kwds against the keyword allow_pickle: bool
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def load_mdp(path: str | Path) -> MDP:
    """Read an MDP written by :func:`save_mdp` (dense or sparse transitions).

    Raises
    ------
    MDPValidationError
        If keys are missing or the content is inconsistent.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            missing = {"features", "initial", "horizon"} - keys
            if missing:
                raise MDPValidationError(f"{path}: missing keys {sorted(missing)}")
            if "transitions" in keys:
                transitions: ArrayLike = data["transitions"]
                n_s = n_a = None
            elif {
                "transitions_data",
                "transitions_indices",
                "transitions_indptr",
                "transitions_shape",
            } <= keys:
                n_s, n_a = (int(x) for x in data["transitions_shape"])
                transitions = sp.csr_matrix(
                    (
                        data["transitions_data"],
                        data["transitions_indices"],
                        data["transitions_indptr"],
                    ),
                    shape=(n_s * n_a, n_s),
                )
            else:
                raise MDPValidationError(f"{path}: missing key 'transitions' (or its sparse form)")
            return MDP.from_arrays(
                transitions,
                data["features"],
                data["initial"],
                int(data["horizon"]),
                n_states=n_s,
                n_actions=n_a,
            )
    except (OSError, ValueError) as exc:
        if isinstance(exc, MDPValidationError):
            raise
        raise MDPValidationError(f"{path}: cannot read MDP file: {exc}") from exc
