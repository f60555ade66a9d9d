#!/usr/bin/env python3
"""Write ``config/learner.yaml`` and the parameter table of docs/parameters.md from the one parameter table.

The table is :data:`feedback_irl_ros.learner.parameters.LEARNER_PARAMETERS`
(name, type, default, range, description, read-only); edit it there and run

    python scripts/gen_params.py          # rewrite both files
    python scripts/gen_params.py --check  # exit 1 when either file is stale (what the tests check)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from feedback_irl_ros.learner.parameter_docs import render_yaml, replace_parameter_table  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Rewrite (or, with ``--check``, compare) the generated files; the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check, write nothing")
    args = parser.parse_args(argv)
    readme = REPO / "docs" / "parameters.md"
    targets = {
        REPO / "config" / "learner.yaml": render_yaml(),
        readme: replace_parameter_table(readme.read_text(encoding="utf-8")),
    }
    stale = [path for path, text in targets.items() if path.read_text(encoding="utf-8") != text]
    if args.check:
        for path in stale:
            print(f"{path.relative_to(REPO)} is stale: run python scripts/gen_params.py")
        return 1 if stale else 0
    for path in stale:
        path.write_text(targets[path], encoding="utf-8")
        print(f"wrote {path.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
