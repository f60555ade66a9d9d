#!/usr/bin/env python3
"""Packaging check: build the package with colcon as a ROS 2 workspace would, and run what it installed.

For each install mode (plain and ``--symlink-install``) this

1. copies the source tree (the files git tracks, plus new ones it does not
   ignore) to ``<scratch>/<mode>/src/feedback_irl_ros``, as a clone would be;
2. runs ``python -m colcon build --packages-select feedback_irl_ros`` there,
   with colcon from ``requirements-colcon.txt`` in this interpreter's venv;
3. checks the install space: the ament resource marker, ``package.xml``,
   ``launch/``, ``config/`` and ``msg_schemas/`` in ``share/feedback_irl_ros``,
   and the ``learner``, ``operator_sim`` and ``feedback_irl`` executables in
   ``lib/feedback_irl_ros`` with this interpreter in their shebang;
4. sources ``install/setup.bash`` and checks that the package is found in the
   ament index and imported from the workspace, and that the schemas come from
   the workspace (the install space's ``share`` for a plain install);
5. starts the installed ``learner`` as ``ros2 run`` would (the executable
   itself), lets it run for a few seconds, stops it with SIGINT to its process
   group and requires exit status 0 and no traceback;
6. (plain install only) runs ``colcon test`` on a few tests that depend on the
   install: the ament index lookup, ``package.xml`` and the launch files (16 tests
   in three files; the whole suite under ``colcon test`` is run by hand, see the README).

Usage::

    python scripts/check_package.py [--keep] [--modes plain symlink] [--no-colcon-test]

Exit status 0 when everything holds, 1 otherwise (the failing step's output is printed).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "feedback_irl_ros"
EXECUTABLES = ("learner", "operator_sim", "feedback_irl")
SHARE_FILES = (
    "package.xml",
    "launch/learner.launch.py",
    "launch/demo.launch.py",
    "config/learner.yaml",
    "config/operator_sim.yaml",
    "msg_schemas/segment.schema.json",
    "msg_schemas/demonstration.schema.json",
    "msg_schemas/preference.schema.json",
    "msg_schemas/star_rating.schema.json",
    "msg_schemas/oracle.schema.json",
)
#: The tests ``colcon test`` runs in the check (those that look at the install, not the whole suite), and the
#: files that hold them (collecting only these spares the import of every other test module).
COLCON_TEST_SELECTION = "ament or schema_lookup or package_xml or rosdep or launch"
COLCON_TEST_FILES = (
    "test/io/test_messages.py",
    "test/ros/test_launch_files.py",
    "test/ros/test_package_xml.py",
)
BAD_OUTPUT = ("Traceback", "leaked semaphore", "Fatal Python error", "Segmentation fault")


class CheckFailed(RuntimeError):
    """A step of the check failed; the message says which and why."""


def source_files(root: Path) -> list[str]:
    """Files a clone of ``root`` would have: tracked ones plus untracked ones git does not ignore."""
    try:
        out = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "ls-files",
                "-z",
                "--cached",
                "--others",
                "--exclude-standard",
            ],
            check=True,
            capture_output=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise CheckFailed(f"cannot list the source files with git: {exc}") from None
    return sorted({name for name in out.decode().split("\0") if name and (root / name).is_file()})


def copy_source(root: Path, dest: Path) -> int:
    """Copy the source tree of ``root`` to ``dest``; the number of files."""
    files = source_files(root)
    for name in files:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, target)
    return len(files)


def run(
    cmd: Sequence[str], cwd: Path, env: dict[str, str], what: str, timeout: float = 600.0
) -> str:
    """Run ``cmd``; its output, or :class:`CheckFailed` with that output."""
    proc = subprocess.run(
        list(cmd),
        cwd=str(cwd),
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=timeout,
    )
    if proc.returncode != 0:
        raise CheckFailed(f"{what} failed (exit {proc.returncode}):\n{proc.stdout[-6000:]}")
    return proc.stdout


def sourced_env(setup: Path, env: dict[str, str]) -> dict[str, str]:
    """The environment after ``source <setup>`` in bash."""
    out = subprocess.run(
        ["bash", "-c", f'source "{setup}" && env -0'], env=env, check=True, capture_output=True
    ).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


def check_install_space(ws: Path, symlink: bool) -> None:
    """The files ``setup.py`` promises, in place (and, for ``--symlink-install``, links into ``src``)."""
    prefix = ws / "install" / PACKAGE
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    missing = [
        str(p)
        for p in [marker, *(prefix / "share" / PACKAGE / f for f in SHARE_FILES)]
        if not p.is_file()
    ]
    for name in EXECUTABLES:
        exe = prefix / "lib" / PACKAGE / name
        if not (exe.is_file() and os.access(exe, os.X_OK)):
            missing.append(f"{exe} (executable)")
        elif exe.read_text(errors="replace").splitlines()[0] != f"#!{sys.executable}":
            raise CheckFailed(
                f"{exe} does not start with #!{sys.executable}: the nodes would run another Python"
            )
    if missing:
        raise CheckFailed("missing from the install space:\n  " + "\n  ".join(missing))
    if symlink:
        launch = prefix / "share" / PACKAGE / "launch" / "learner.launch.py"
        if not (launch.is_symlink() and launch.resolve().is_relative_to(ws / "src")):
            raise CheckFailed(
                f"{launch} should link into the workspace's src with --symlink-install"
            )


_PROBE = r"""
import sys
from pathlib import Path
from ament_index_python.packages import get_package_share_directory
import feedback_irl_ros
from feedback_irl_ros.io.schemas import find_schema_dir
print(get_package_share_directory("feedback_irl_ros"))
print(Path(feedback_irl_ros.__file__).resolve())
print(find_schema_dir().resolve())
"""


def check_lookups(ws: Path, env: dict[str, str], symlink: bool) -> None:
    """With the workspace sourced: the ament index, the imported package and the schemas are the workspace's."""
    share, module, schemas = run(
        [sys.executable, "-c", _PROBE], ws, env, "the lookup probe"
    ).split()[-3:]
    share_dir = ws / "install" / PACKAGE / "share" / PACKAGE
    if Path(share) != share_dir:
        raise CheckFailed(f"ament index: {PACKAGE} found at {share}, expected {share_dir}")
    expected_code = ws / "src" / PACKAGE if symlink else ws / "install" / PACKAGE
    if not Path(module).is_relative_to(expected_code.resolve()):
        raise CheckFailed(f"{PACKAGE} imported from {module}, expected under {expected_code}")
    expected_schemas = (
        ws / "src" / PACKAGE / "msg_schemas" if symlink else share_dir / "msg_schemas"
    ).resolve()
    if Path(schemas) != expected_schemas:
        raise CheckFailed(f"schemas found in {schemas}, expected {expected_schemas}")


def check_learner_runs(
    ws: Path, env: dict[str, str], log: Path, run_seconds: float = 3.0
) -> float:
    """Start the installed learner, let it run, SIGINT its process group; seconds it took to stop."""
    exe = ws / "install" / PACKAGE / "lib" / PACKAGE / "learner"
    ns = f"/package_check_{os.getpid()}"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [str(exe), "--ros-args", "-r", f"__ns:={ns}", "-p", "store_path:=none"],
            cwd=str(ws),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 60.0
        while "learning on" not in log.read_text(errors="replace"):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise CheckFailed(
                    f"the installed learner did not start (exit {proc.poll()}):\n"
                    + log.read_text(errors="replace")[-4000:]
                )
            time.sleep(0.1)
        time.sleep(run_seconds)
        if proc.poll() is not None:
            raise CheckFailed(
                f"the installed learner exited by itself ({proc.returncode}):\n"
                + log.read_text(errors="replace")[-4000:]
            )
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal of `ros2 run` does
        code = proc.wait(timeout=20.0)
        stop_seconds = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    text = log.read_text(errors="replace")
    bad = [b for b in BAD_OUTPUT if b in text]
    if code != 0 or bad:
        raise CheckFailed(
            f"the installed learner stopped with exit {code}{' and ' + ', '.join(bad) if bad else ''}:\n"
            + text[-4000:]
        )
    return stop_seconds


def check_mode(scratch: Path, mode: str, base_env: dict[str, str], colcon_test: bool) -> None:
    """Build, inspect, source and run one install mode; prints a line per step."""
    t0 = time.monotonic()
    symlink = mode == "symlink"
    ws = scratch / mode
    n = copy_source(REPO, ws / "src" / PACKAGE)
    build = [sys.executable, "-m", "colcon", "build", "--packages-select", PACKAGE]
    if symlink:
        build.append("--symlink-install")
    run(build, ws, base_env, f"colcon build ({mode})")
    check_install_space(ws, symlink)
    env = sourced_env(ws / "install" / "setup.bash", base_env)
    check_lookups(ws, env, symlink)
    stop = check_learner_runs(ws, env, scratch / f"learner_{mode}.log")
    print(
        f"check_package: {mode}: {n} source files, built, install space complete, installed learner ran and "
        f"stopped on SIGINT in {stop:.1f} s with exit 0 ({time.monotonic() - t0:.0f} s)",
        flush=True,
    )
    if colcon_test:
        t1 = time.monotonic()
        out = run(
            [
                sys.executable,
                "-m",
                "colcon",
                "test",
                "--packages-select",
                PACKAGE,
                "--pytest-args",
                "-q",
                "-k",
                COLCON_TEST_SELECTION,
                *COLCON_TEST_FILES,
            ],
            ws,
            base_env,
            "colcon test",
        )
        result = run(
            [sys.executable, "-m", "colcon", "test-result", "--all", "--verbose"],
            ws,
            base_env,
            "colcon test-result (failed tests)",
        )
        summary = [line for line in result.splitlines() if line.startswith("Summary:")]
        if (
            not summary
            or " 0 errors, 0 failures" not in summary[-1]
            or "Summary: 0 tests" in summary[-1]
        ):
            raise CheckFailed(
                f"colcon test: {summary[-1] if summary else 'no summary'}\n{out[-3000:]}\n{result}"
            )
        print(
            f"check_package: {mode}: colcon test ({COLCON_TEST_SELECTION}): {summary[-1].split(': ', 1)[1]} "
            f"({time.monotonic() - t1:.0f} s)",
            flush=True,
        )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--modes", nargs="+", choices=("plain", "symlink"), default=["plain", "symlink"]
    )
    p.add_argument("--no-colcon-test", action="store_true", help="skip the colcon test step")
    p.add_argument("--keep", action="store_true", help="keep the scratch workspaces (printed)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the check; 0 when every step passed."""
    args = _parser().parse_args(argv)
    try:
        import colcon_core  # noqa: F401
    except ImportError:
        print(
            "check_package: colcon is not installed here (bash scripts/setup_env.sh installs it from "
            "requirements-colcon.txt)",
            file=sys.stderr,
        )
        return 1
    scratch = Path(tempfile.mkdtemp(prefix="feedback_irl_package_check_"))
    base_env = dict(os.environ)
    for key in (
        "AMENT_PREFIX_PATH",
        "COLCON_PREFIX_PATH",
        "PYTHONPATH",
    ):  # nothing from another workspace
        base_env.pop(key, None)
    base_env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    base_env["PYTHONUNBUFFERED"] = "1"
    t0 = time.monotonic()
    try:
        for mode in args.modes:
            check_mode(
                scratch, mode, base_env, colcon_test=mode == "plain" and not args.no_colcon_test
            )
    except (CheckFailed, subprocess.TimeoutExpired) as exc:
        print(f"check_package: FAILED: {exc}", file=sys.stderr, flush=True)
        print(f"check_package: scratch workspaces kept in {scratch}", file=sys.stderr)
        return 1
    print(f"check_package: passed in {time.monotonic() - t0:.0f} s", flush=True)
    if args.keep:
        print(f"check_package: scratch workspaces in {scratch}")
    else:
        shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
