"""The world model named by a spec string: ``gridworld`` / ``gridworld:N`` or an MDP ``.npz`` path.

The node's ``mdp`` parameter, ``learn`` and the benchmarks name their MDP this way.
"""

from __future__ import annotations

from pathlib import Path

from .gridworld import gridworld, parse_gridworld_spec
from .mdp import MDP, MDPValidationError, load_mdp

__all__ = ["load_mdp_spec"]


def load_mdp_spec(spec: str | Path) -> MDP:
    """Load the world model named by a spec: ``gridworld`` / ``gridworld:N`` or an MDP ``.npz`` path.

    Raises
    ------
    ValueError
        Malformed spec, missing file, or an invalid MDP (:class:`~.mdp.MDPValidationError`),
        with a message that names the spec.
    """
    spec = str(spec).strip()
    n = parse_gridworld_spec(spec)
    if n is not None:
        return gridworld(n)
    path = Path(spec).expanduser()
    if not path.is_file():
        raise ValueError(
            f"mdp {spec!r}: expected 'gridworld:N' or the path of an MDP .npz file (no such file)"
        )
    try:
        return load_mdp(path)
    except MDPValidationError as exc:
        raise ValueError(f"mdp {spec!r}: {exc}") from None
