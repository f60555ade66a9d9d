"""One command line: ``python -m feedback_irl_ros COMMAND ...``.

Commands
--------
learn MDP FEEDBACK --out RESULT.npz
    Offline learning (no ROS) from a JSONL feedback file, a rosbag2 bag or a store.
suggest MDP FEEDBACK [--k 10] [--out QUERIES.json]
    The queries the operator should answer next (the query_suggestions JSON), no ROS.
forget STORE [--ids ID ...] [--source S] [--since T] [--until T] [--reason R] [--purge]
    Forget stored items (tombstones; the learner must be stopped); ``--list`` shows the record.
export STORE|BAG --out FEEDBACK.jsonl
    Write the items that count as the JSONL that ``learn`` reads (ids, sources, stamps, receive times).
example [--out DIR]
    Offline example on the built-in 8x8 gridworld: writes an MDP, a JSONL file of
    synthetic feedback of all four kinds, learns from it and reports the error.
gridworld N --out MDP.npz
    Write the paper's N x N gridworld as an MDP file.
learner [--ros-args ...]
    The ROS 2 learner node.
operator-sim [--ros-args ...]
    The simulated operator station node.
demo [--duration S]
    Learner + operator sim on the default gridworld, with progress and plots.
replay BAG [--rate R] [--loop] [--topics ...] [--key KEY ...]
    Play a bag's feedback topics into a running learner (signed with KEY, if given).
keygen STATION --out DIR
    Make an Ed25519 key pair for a station: DIR/STATION.key (mode 0600), public key
    added to DIR/keyring.yaml (the learner's `keyring` parameter).
sign KEY [--kind KIND] < MESSAGES
    Sign one JSON message, or JSON Lines (a message or a {kind, message} record a
    line), and print them signed in the same form (docs/signing.md).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # (the commands import what they use when they run: a fast --help)
    from .core.mdp import MDP
    from .offline import FeedbackLoad

_ROS_COMMANDS = {
    "learner": "feedback_irl_ros.nodes.learner_node",
    "operator-sim": "feedback_irl_ros.nodes.operator_sim_node",
    "demo": "feedback_irl_ros.nodes.demo",
    "replay": "feedback_irl_ros.nodes.replay",
}


def _solver_arguments(parser: argparse.ArgumentParser) -> None:
    from .core.solvers import DEFAULT_MODEL, MODEL_L2, MODELS

    parser.add_argument(
        "--model",
        choices=MODELS,
        default=DEFAULT_MODEL,
        help=f"learning model (default {DEFAULT_MODEL}): the probabilistic feedback model with "
        "learned operator noise, or the paper's hard constraints solved by ADMM",
    )
    parser.add_argument(
        "--l2",
        type=float,
        default=None,
        help="weight of l2/2 |theta|^2 (the likelihood model's prior precision); default: "
        + ", ".join(f"{m} {v:g}" for m, v in MODEL_L2.items()),
    )
    parser.add_argument("--rho", type=float, default=None, help="initial ADMM penalty")
    parser.add_argument(
        "--multiplier-cap",
        type=float,
        default=None,
        help="constraints model: cap C on the multipliers, each constraint becomes an exact "
        "L1 penalty; omit for hard constraints (no meaning under the likelihood model)",
    )
    parser.add_argument("--eps-abs", type=float, default=None, help="absolute KKT tolerance")
    parser.add_argument("--eps-rel", type=float, default=None, help="relative KKT tolerance")
    parser.add_argument("--max-iterations", type=int, default=None, help="ADMM iteration bound")
    parser.add_argument(
        "--max-stars", type=int, default=10, help="star ratings are 1..max_stars (default 10)"
    )


def _settings(args: argparse.Namespace):
    from .core.solvers import SolverSettings

    kw = {"l2": args.l2, "multiplier_cap": args.multiplier_cap, "model": args.model}
    for name in ("rho", "eps_abs", "eps_rel", "max_iterations"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return SolverSettings(**kw)


def _load_feedback_or_report(args: argparse.Namespace, mdp: MDP) -> FeedbackLoad | None:
    """``args.feedback`` loaded for ``mdp`` (invalid items reported on stderr), or None after an error."""
    from .io.feedback_files import FeedbackFileError
    from .offline import load_feedback

    try:
        loaded = load_feedback(
            args.feedback, mdp, max_stars=args.max_stars, skip_invalid=args.skip_invalid
        )
    except FeedbackFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    except OSError as exc:
        print(f"error: {args.feedback}: {exc}", file=sys.stderr)
        return None
    for where, reason in loaded.rejected:
        print(f"rejected: {where}: {reason}", file=sys.stderr)
    return loaded


def _cmd_learn(args: argparse.Namespace) -> int:
    from .core.mdp import MDPValidationError
    from .offline import learn, load_mdp_spec, summary, write_result

    try:
        mdp = load_mdp_spec(args.mdp)
    except (MDPValidationError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        settings = _settings(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    loaded = _load_feedback_or_report(args, mdp)
    if loaded is None:
        return 2
    counts: dict[str, int] = {}
    for msg in loaded.items:
        counts[msg.kind] = counts.get(msg.kind, 0) + 1
    result = learn(mdp, loaded.items, settings)
    write_result(args.out, mdp, result, counts)
    print(summary(result, counts))
    if loaded.duplicates:
        print(f"ignored {loaded.duplicates} repeated ids")
    print(f"wrote {args.out}")
    return 0 if result.success else 1


def _cmd_suggest(args: argparse.Namespace) -> int:
    import numpy as np

    from .core.queries import SuggestionSettings, suggest_queries
    from .core.solvers import SolveStatus
    from .io.messages import MessageError
    from .io.queries import encode_suggestions, parse_query_candidates
    from .offline import learn, load_mdp_spec

    if args.model != "likelihood":
        print("error: --model: suggestions need the likelihood model's posterior", file=sys.stderr)
        return 2
    try:
        mdp = load_mdp_spec(args.mdp)
        base = _settings(args)
        query_settings = SuggestionSettings(
            k=args.k,
            scorer=args.scorer,
            kinds=tuple(args.kinds),
            pool=args.pool,
            segment_length=(
                SuggestionSettings.segment_length
                if args.segment_length is None
                else args.segment_length or None
            ),
            per_start=SuggestionSettings.per_start if args.per_start is None else args.per_start,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    station = []
    if args.candidates:
        try:
            station = parse_query_candidates(Path(args.candidates).read_bytes(), mdp)
        except OSError as exc:
            print(f"error: {args.candidates}: {exc}", file=sys.stderr)
            return 2
        except MessageError as exc:
            print(f"error: {args.candidates}: {exc}", file=sys.stderr)
            return 2
    loaded = _load_feedback_or_report(args, mdp)
    if loaded is None:
        return 2
    import dataclasses

    result = learn(mdp, loaded.items, dataclasses.replace(base, posterior=True))
    if result.posterior is None:
        print(
            f"error: the solve did not converge ({SolveStatus(result.status).name}: "
            f"{result.message}); no posterior to score queries under",
            file=sys.stderr,
        )
        return 1
    rng = np.random.default_rng(args.seed)
    out = suggest_queries(mdp, result.posterior, query_settings, rng, station_segments=station)
    text = encode_suggestions(out)
    if args.out in (None, "-"):
        print(text)
    else:
        Path(args.out).write_text(text + "\n")
        print(
            f"{len(out.queries)} queries from {out.candidates} candidates over "
            f"{out.feedback_items} feedback items ({out.scorer}, {out.seconds:.2f} s of scoring)",
            file=sys.stderr,
        )
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _cmd_example(args: argparse.Namespace) -> int:
    import numpy as np

    from .core.gridworld import gridworld
    from .core.mdp import save_mdp
    from .core.metrics import misprediction_error
    from .io.feedback_files import encode_feedback_line
    from .offline import learn, load_feedback, summary, write_result
    from .sim.synthetic_messages import SyntheticStation

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    mdp = gridworld(args.size)
    true_theta = rng.uniform(0, 100, mdp.n_features)
    save_mdp(mdp, out / "mdp.npz")
    station = SyntheticStation(mdp, true_theta, rng, source="example")
    messages = (
        [station.demonstration() for _ in range(2)]
        + [station.preference() for _ in range(args.preferences)]
        + [station.star_rating() for _ in range(args.ratings)]
        + [station.oracle() for _ in range(args.oracle)]
    )
    lines = [encode_feedback_line(kind, body) for kind, body in messages]
    (out / "feedback.jsonl").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'mdp.npz'} and {out / 'feedback.jsonl'} ({len(lines)} lines)")

    loaded = load_feedback(out / "feedback.jsonl", mdp)
    demos_only = [m for m in loaded.items if m.kind == "demonstration"]
    settings = _settings(args)
    base = learn(mdp, demos_only, settings)
    result = learn(mdp, loaded.items, settings)
    counts: dict[str, int] = {}
    for msg in loaded.items:
        counts[msg.kind] = counts.get(msg.kind, 0) + 1
    write_result(out / "result.npz", mdp, result, counts)
    print(summary(result, counts))
    err_base = misprediction_error(mdp, base.theta, true_theta)
    err = misprediction_error(mdp, result.theta, true_theta)
    print(f"misprediction error: demonstrations only {err_base:.3f} -> all feedback {err:.3f}")
    print(
        json.dumps(
            {
                "misprediction_error_demos_only": round(err_base, 4),
                "misprediction_error_all": round(err, 4),
            }
        )
    )
    try:
        _plot_example(out / "reward_map.png", args.size, true_theta, base.theta, result.theta)
        print(f"wrote {out / 'reward_map.png'}")
    except ImportError:
        print("matplotlib not installed: no plot")
    return 0


def _plot_example(path: Path, n: int, true_theta, base_theta, theta) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    for ax, (title, th) in zip(
        axes,
        [
            ("true reward", true_theta),
            ("learned: demonstrations only", base_theta),
            ("learned: all feedback", theta),
        ],
    ):
        im = ax.imshow(th.reshape(n, n), cmap="viridis")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _cmd_gridworld(args: argparse.Namespace) -> int:
    from .core.gridworld import gridworld
    from .core.mdp import save_mdp

    save_mdp(gridworld(args.n, horizon=args.horizon), args.out)
    print(f"wrote {args.out}")
    return 0


def _cmd_keygen(args: argparse.Namespace) -> int:
    from .io.signing import SigningError, keygen

    try:
        key_path, keyring_path = keygen(args.station, args.out, force=args.force)
    except (SigningError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {key_path} (private, mode 0600) and added its public key to {keyring_path}")
    return 0


def _sign_one(key, obj: object, kind: str | None) -> object:
    """The signed form of one decoded JSON value: a bare message or a ``{kind, message}`` record."""
    from .io.messages import MessageError, validate_against_schema
    from .io.signing import SigningError, infer_kind

    if not isinstance(obj, dict):
        raise SigningError("expected a JSON object (a message, or a {kind, message} record)")
    record = set(obj) == {"kind", "message"}
    message = obj["message"] if record else obj
    if not isinstance(message, dict):
        raise SigningError("message: expected a JSON object")
    kind = obj["kind"] if record else (kind or infer_kind(message))
    if kind not in ("demonstration", "preference", "star_rating", "oracle"):
        raise SigningError(f"unknown feedback kind {kind!r}")
    signed = key.sign(kind, message)
    try:
        validate_against_schema(kind, signed)
    except MessageError as exc:
        raise SigningError(f"not a valid {kind} message: {exc}") from None
    return {"kind": kind, "message": signed} if record else signed


def _cmd_sign(args: argparse.Namespace) -> int:
    from .io.messages import MessageError, decode_json
    from .io.signing import SigningError, StationKey, key_file_warning

    try:
        key = StationKey.load(args.key, args.source)
    except SigningError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    warning = key_file_warning(args.key)
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    text = sys.stdin.buffer.read().decode("utf-8-sig", "replace")

    def dump(value: object) -> str:
        return json.dumps(value, separators=(",", ":"), allow_nan=False)

    try:
        single = decode_json(text) if text.strip() else None
    except MessageError:
        single = None  # not one JSON value: JSON Lines
    out: list[str] = []
    try:
        if isinstance(single, dict):
            out.append(dump(_sign_one(key, single, args.kind)))
        else:
            for lineno, line in enumerate(text.splitlines(), start=1):
                if not line.strip() or line.lstrip().startswith("#"):
                    out.append(line)
                    continue
                try:
                    out.append(dump(_sign_one(key, decode_json(line), args.kind)))
                except (MessageError, SigningError) as exc:
                    raise SigningError(f"line {lineno}: {exc}") from None
    except (MessageError, SigningError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write("".join(line + "\n" for line in out))
    return 0


def _time(text: str) -> float:
    """Seconds since the epoch, from a number or an ISO 8601 date and time (UTC unless it says)."""
    import datetime

    try:
        return float(text)
    except ValueError:
        pass
    try:
        when = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither seconds since the epoch nor an ISO 8601 time"
        ) from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return when.timestamp()


def _cmd_forget(args: argparse.Namespace) -> int:
    import getpass

    from .io.forget import ForgetRequest
    from .io.store import FeedbackStore, Selection, StoreError, stored_signature

    try:
        signature = stored_signature(args.store)
        with FeedbackStore(args.store, signature, owner="python -m feedback_irl_ros forget") as st:
            if args.list:
                for rec in st.forgets():
                    print(json.dumps(rec.__dict__, sort_keys=True))
                return 0
            if not (
                args.ids
                or args.source is not None
                or args.since is not None
                or args.until is not None
            ):
                if args.purge:
                    print(f"purged {st.purge()} forgotten items")
                    return 0
                print(
                    "error: give --ids, --source, --since or --until (or --purge, --list)",
                    file=sys.stderr,
                )
                return 2
            try:
                selection = Selection(
                    tuple(args.ids) if args.ids else None, args.source, args.since, args.until
                )
            except ValueError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            request = ForgetRequest(
                selection, args.reason, args.requested_by or getpass.getuser(), args.id, args.purge
            )
            outcome = st.forget(
                selection,
                reason=request.reason,
                requested_by=request.requested_by,
                request_id=request.request_id,
                purge=False,
            )
            purged = st.purge(outcome.forget_id) if args.purge and not outcome.repeated else 0
            print(
                json.dumps(
                    {
                        "forgotten": outcome.total,
                        "counts": outcome.counts,
                        "forget_id": outcome.forget_id,
                        "repeated": outcome.repeated,
                        "purged": purged,
                        "left": st.counts_by_kind(),
                    }
                )
            )
    except StoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .io.feedback_files import FeedbackFileError
    from .io.store import StoreError, stored_signature
    from .offline import export_feedback, is_store, load_feedback, load_mdp_spec

    source = Path(args.source)
    try:
        if args.mdp is not None:
            mdp = load_mdp_spec(args.mdp)
        elif is_store(source):
            mdp = None
        else:
            print("error: --mdp is needed to read a bag or a JSONL file", file=sys.stderr)
            return 2
        if mdp is None:
            n = _export_raw(source, args.out, stored_signature(source))
        else:
            loaded = load_feedback(source, mdp, skip_invalid=True)
            for where, reason in loaded.rejected:
                print(f"rejected: {where}: {reason}", file=sys.stderr)
            n = export_feedback(loaded, args.out)
            if loaded.forget_requests:
                print(f"applied {loaded.forget_requests} forget requests: {loaded.forgotten}")
    except (StoreError, FeedbackFileError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {n} items to {args.out}")
    return 0


def _export_raw(store_path: Path, out: str, signature) -> int:
    """A store's items that count, payloads as accepted (no MDP needed), as JSONL lines."""
    from .io.store import FeedbackStore

    tmp = Path(out).with_name(Path(out).name + ".tmp")
    n = 0
    with (
        FeedbackStore(store_path, signature, verify=False, owner="export") as st,
        open(tmp, "w", encoding="utf-8") as fh,
    ):
        for kind, payload, received_ns in st.iter_export():
            body = json.loads(payload)
            fh.write(
                json.dumps(
                    {"kind": kind, "message": body, "received": received_ns / 1e9},
                    separators=(",", ":"),
                )
                + "\n"
            )
            n += 1
    tmp.replace(out)
    return n


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the offline commands (ROS commands parse their own)."""
    parser = argparse.ArgumentParser(
        prog="python -m feedback_irl_ros",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("learn", help="learn offline from a JSONL file, a bag or a store")
    p.add_argument("mdp", help="MDP .npz file, or gridworld:N")
    p.add_argument(
        "feedback",
        help="JSONL file ({kind, message} per line), rosbag2 bag directory / .mcap, or a "
        "learner's store (.sqlite3; its forgotten items left out)",
    )
    p.add_argument("--out", required=True, help="result .npz")
    p.add_argument("--skip-invalid", action="store_true", help="report invalid lines and go on")
    _solver_arguments(p)
    p.set_defaults(func=_cmd_learn)
    q = sub.add_parser("suggest", help="the queries to ask next (query_suggestions JSON), no ROS")
    q.add_argument("mdp", help="MDP .npz file, or gridworld:N")
    q.add_argument(
        "feedback", help="JSONL file ({kind, message} per line) or rosbag2 bag directory / .mcap"
    )
    q.add_argument("--out", default=None, help="QUERIES.json (default: standard output)")
    q.add_argument("--k", type=int, default=10, help="queries in the batch (default 10)")
    q.add_argument(
        "--scorer",
        choices=("information_gain", "volume_removal"),
        default="volume_removal",
        help="APReL's volume removal (default: docs/decisions/008-active-queries-scorer.md) or the "
        "expected information gain",
    )
    q.add_argument(
        "--kinds",
        nargs="+",
        choices=("preference", "star_rating"),
        default=["preference", "star_rating"],
        help="query kinds to suggest (ratings need two star levels in the feedback)",
    )
    q.add_argument("--pool", type=int, default=120, help="segments sampled from the policies")
    q.add_argument(
        "--segment-length",
        type=int,
        default=None,
        help="steps of a sampled segment (default 5; 0: the horizon)",
    )
    q.add_argument(
        "--per-start",
        type=int,
        default=None,
        help="sampled segments per start state (default 8)",
    )
    q.add_argument("--candidates", default=None, help="a query_candidates JSON file of a station")
    q.add_argument("--seed", type=int, default=None, help="seed of the candidate sampling")
    q.add_argument("--skip-invalid", action="store_true", help="report invalid lines and go on")
    _solver_arguments(q)
    q.set_defaults(func=_cmd_suggest)
    f = sub.add_parser(
        "forget",
        help="forget stored items (tombstones) while the learner is stopped",
        description="Tombstone the stored items that meet every criterion given; the store "
        "records who, when and why. A restart does not bring them back.",
    )
    f.add_argument("store", help="the learner's store (.sqlite3)")
    f.add_argument("--ids", nargs="+", help="ids of the items to forget")
    f.add_argument("--source", help="forget the items of this source")
    f.add_argument("--since", type=_time, help="received at or after (seconds or ISO 8601)")
    f.add_argument("--until", type=_time, help="received before (seconds or ISO 8601)")
    f.add_argument("--reason", help="why, for the record")
    f.add_argument("--requested-by", help="who, for the record (default: the user)")
    f.add_argument("--id", help="request id: a request is applied once")
    f.add_argument(
        "--purge",
        action="store_true",
        help="also erase what the items said; alone: purge every forgotten item",
    )
    f.add_argument("--list", action="store_true", help="print the forget record and exit")
    f.set_defaults(func=_cmd_forget)
    x = sub.add_parser("export", help="write a store's or a bag's items as learn's JSONL")
    x.add_argument("source", help="a learner's store (.sqlite3), a bag or a JSONL file")
    x.add_argument("--out", required=True, help="the JSONL file to write")
    x.add_argument("--mdp", help="MDP .npz or gridworld:N (needed for a bag; checks a store)")
    x.set_defaults(func=_cmd_export)
    e = sub.add_parser("example", help="offline example on the built-in gridworld")
    e.add_argument("--out", default="out/example")
    e.add_argument("--size", type=int, default=8)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--preferences", type=int, default=300)
    e.add_argument("--ratings", type=int, default=100)
    e.add_argument("--oracle", type=int, default=10)
    _solver_arguments(e)
    e.set_defaults(func=_cmd_example)
    g = sub.add_parser("gridworld", help="write the paper's gridworld as an MDP .npz")
    g.add_argument("n", type=int)
    g.add_argument("--horizon", type=int, default=20)
    g.add_argument("--out", required=True)
    g.set_defaults(func=_cmd_gridworld)
    k = sub.add_parser("keygen", help="make an Ed25519 key pair for a station")
    k.add_argument("station", help="the station's name: the `source` its messages carry")
    k.add_argument("--out", required=True, help="directory of the key and of keyring.yaml")
    k.add_argument(
        "--force",
        action="store_true",
        help="replace the station's key (its old public key leaves the keyring)",
    )
    k.set_defaults(func=_cmd_keygen)
    s = sub.add_parser("sign", help="sign feedback messages read from standard input")
    s.add_argument("key", help="the station's private key file (STATION.key)")
    s.add_argument(
        "--source", default=None, help="the station's name (default: the key file's name)"
    )
    s.add_argument(
        "--kind",
        choices=("demonstration", "preference", "star_rating", "oracle"),
        default=None,
        help="the kind of bare messages (default: told by their members)",
    )
    s.set_defaults(func=_cmd_sign)
    for name in _ROS_COMMANDS:
        sub.add_parser(name, help=f"ROS 2: {name} (see --help of the command)", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("learner", "operator-sim"):
        from .nodes.executables import run_executable  # owns the signals before the node's imports

        return run_executable(argv[0].replace("-", "_"), argv[1:])
    if argv and argv[0] in _ROS_COMMANDS:
        module = importlib.import_module(_ROS_COMMANDS[argv[0]])
        return int(module.main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
