"""The query-scoring worker process: suggestion rounds away from the node's GIL.

In the node (``solver_process:=true``) a suggestion round runs here, not in a thread of the node:
numpy's element-wise work holds the GIL, and a round scored in a thread took a third of the
ingest rate with it (measured at 32x32, ``benchmarks/README.md``).  The worker takes a round's
posterior, runs the :class:`~feedback_irl_ros.core.queries.SuggestionJob` in steps of at most
``budget`` seconds, one every ``tick`` seconds (so that it takes at most that share of a core
from the solver), and answers with the batch.  A newer round that arrives meanwhile replaces the
one being scored.  Like the solver worker it leaves the node's process group, ignores the stop
signals and runs at lower CPU priority (:mod:`.worker`).
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

import numpy as np

from ..core.mdp import MDP
from ..core.queries import SuggestionJob
from .worker import WORKER_NICENESS, leave_stop_signals_to_parent

__all__ = ["scoring_worker"]


def scoring_worker(conn: Any, mdp: MDP, tick: float) -> None:
    """Entry point of the scoring process.

    Requests: ``("round", token, posterior, settings, station_segments, id_prefix, seed, budget)``
    and ``("close",)``.  Answers: ``("done", token, suggestions, cpu_seconds)`` or
    ``("error", token, text)``.
    """
    leave_stop_signals_to_parent()
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)
    conn.send(("ready", os.getpid()))
    pending: Any = None
    while True:
        if pending is None:
            try:
                pending = conn.recv()
            except (EOFError, OSError):
                return
        request, pending = pending, None
        if request[0] != "round":
            return
        _, token, posterior, settings, station, prefix, seed, budget = request
        try:
            job = SuggestionJob(
                mdp,
                posterior,
                settings,
                np.random.default_rng(seed),
                station_segments=station,
                id_prefix=prefix,
            )
            while not job.done:
                start = time.perf_counter()
                job.run(budget)
                if conn.poll():  # a newer round (or close) replaces this one
                    pending = conn.recv()
                    break
                if not job.done:
                    time.sleep(max(0.0, tick - (time.perf_counter() - start)))
            else:
                conn.send(("done", token, job.result, job.seconds))
        except (EOFError, OSError):
            return
        except Exception as exc:
            try:
                conn.send(("error", token, f"{type(exc).__name__}: {exc}"))
            except (OSError, ValueError):
                return
