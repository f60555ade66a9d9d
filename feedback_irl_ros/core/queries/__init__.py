"""Active queries: which question to ask the operator next, scored under the learner's posterior.

The likelihood model's Laplace posterior
(:class:`~feedback_irl_ros.core.solvers.likelihood.posterior.LaplacePosterior`) with each station's
learned rationality and error rate says how likely each answer to a query is, and how much each
answer would move the reward.  Modules, one idea each: :mod:`.candidates` (segments from the
current, exploratory and uniform policies, or offered by a station), :mod:`.scoring` (expected
information gain and volume removal of preference and rating queries), :mod:`.selection` (a
batch without near-duplicates) and :mod:`.suggest` (one round as a budgeted job, and its JSON).
"""

from .candidates import EXPLORATION_TEMPERATURES, QuerySegment, count_matrix, sample_segments
from .scoring import QueryScores, entropy_bits, score_pairs, score_ratings
from .selection import select_diverse
from .suggest import (
    DEFAULT_SCORER,
    MIN_GAIN,
    SCORERS,
    Query,
    SuggestionJob,
    Suggestions,
    SuggestionSettings,
    suggest_queries,
)

__all__ = [
    "DEFAULT_SCORER",
    "EXPLORATION_TEMPERATURES",
    "MIN_GAIN",
    "SCORERS",
    "Query",
    "QueryScores",
    "QuerySegment",
    "SuggestionJob",
    "SuggestionSettings",
    "Suggestions",
    "count_matrix",
    "entropy_bits",
    "sample_segments",
    "score_pairs",
    "score_ratings",
    "select_diverse",
    "suggest_queries",
]
