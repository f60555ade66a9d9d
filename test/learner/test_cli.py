"""The offline command line: `learn` from JSONL, its output file, and its errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.__main__ import main
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.mdp import save_mdp

ROOT = Path(__file__).resolve().parents[2]


def _line(kind: str, message: dict) -> str:
    return json.dumps({"kind": kind, "message": message})


@pytest.fixture()
def small_files(tmp_path: Path) -> tuple[Path, Path]:
    mdp = gridworld(3, horizon=4)
    save_mdp(mdp, tmp_path / "mdp.npz")
    lines = [
        _line(
            "demonstration",
            {"trajectory": {"states": [0, 1, 2, 5], "actions": [3, 3, 1, 4]}, "id": "d1"},
        ),
        _line(
            "preference",
            {
                "preferred": {"states": [8, 8], "actions": [4, 4]},
                "rejected": {"states": [0, 0], "actions": [4, 4]},
                "id": "p1",
            },
        ),
        _line(
            "star_rating",
            {"segment": {"feature_counts": {"indices": [4], "values": [2.0]}}, "stars": 3},
        ),
        _line("star_rating", {"segment": {"states": [1], "actions": []}, "stars": 1}),
        _line(
            "oracle", {"segment": {"feature_counts": [0, 0, 0, 0, 0, 0, 0, 0, 1.0]}, "reward": 5.0}
        ),
    ]
    (tmp_path / "fb.jsonl").write_text("\n".join(lines) + "\n")
    return tmp_path / "mdp.npz", tmp_path / "fb.jsonl"


def test_learn_writes_documented_keys(small_files, tmp_path: Path, capsys) -> None:
    mdp_path, fb_path = small_files
    out = tmp_path / "result.npz"
    assert (
        main(
            [
                "learn",
                str(mdp_path),
                str(fb_path),
                "--out",
                str(out),
                "--model",
                "constraints",
                "--eps-abs",
                "1e-7",
                "--eps-rel",
                "1e-7",
            ]
        )
        == 0
    )
    with np.load(out) as r:
        for key in (
            "theta",
            "policy",
            "eta",
            "status",
            "iterations",
            "solve_seconds",
            "max_violation",
        ):
            assert key in r.files
        assert str(r["model"]) == "constraints" and json.loads(str(r["noise"])) == []
        assert r["policy"].shape == (4, 9, 5)
        assert int(r["status"]) == 0
        theta = r["theta"]
        # the oracle pins state 8's reward; the preference orders 8 over 0; the ratings order 4 over 1
        assert abs(theta[8] - 5.0) < 1e-4
        assert 2 * theta[8] >= 2 * theta[0] - 1e-4
        assert 2 * theta[4] >= theta[1] - 1e-4
        assert list(r["counts"]) == [1, 1, 2, 1]
    assert "CONVERGED" in capsys.readouterr().out


def test_learn_with_the_likelihood_model_reports_the_learned_noise(
    small_files, tmp_path: Path, capsys
) -> None:
    mdp_path, fb_path = small_files
    out = tmp_path / "result.npz"
    assert (
        main(["learn", str(mdp_path), str(fb_path), "--out", str(out)]) == 0
    )  # the default model
    text = capsys.readouterr().out
    assert "model: likelihood" in text and "noise: preference" in text and "noise: oracle" in text
    assert "noise: demonstration" in text
    with np.load(out) as r:
        assert str(r["model"]) == "likelihood" and int(r["status"]) == 0
        noise = json.loads(str(r["noise"]))
        assert {(n["kind"], n["source"]) for n in noise} == {
            ("preference", ""),
            ("star_rating", ""),
            ("oracle", ""),
            ("demonstration", ""),  # its rationality (the reference) and lapse rate
        }
        for key in (
            "conflict_ids",
            "conflict_kinds",
            "conflict_indices",
            "conflict_probabilities",
            "conflict_error_probabilities",
        ):
            assert key in r.files
        assert np.all(np.isfinite(r["theta"])) and np.all(np.isfinite(r["policy"]))
        theta = r["theta"]
        assert (
            theta[8] > theta[0] and theta[4] > theta[1]
        )  # the preference and the ratings, softly


def test_learn_refuses_an_unknown_model(small_files, tmp_path: Path, capsys) -> None:
    mdp_path, fb_path = small_files
    with pytest.raises(SystemExit):
        main(
            [
                "learn",
                str(mdp_path),
                str(fb_path),
                "--out",
                str(tmp_path / "r.npz"),
                "--model",
                "bayes",
            ]
        )
    assert "invalid choice" in capsys.readouterr().err


def test_learn_accepts_gridworld_spec(small_files, tmp_path: Path) -> None:
    _, fb_path = small_files
    lines = fb_path.read_text().splitlines()
    # a 3x3 grid with T=4 differs from gridworld:3 (T=20): the demonstration has the wrong length
    assert main(["learn", "gridworld:3", str(fb_path), "--out", str(tmp_path / "r.npz")]) == 2
    (tmp_path / "ok.jsonl").write_text("\n".join(lines[1:]) + "\n")
    assert (
        main(
            ["learn", "gridworld:3", str(tmp_path / "ok.jsonl"), "--out", str(tmp_path / "r.npz")]
        )
        == 0
    )


def test_learn_names_line_field_and_reason(small_files, tmp_path: Path, capsys) -> None:
    mdp_path, fb_path = small_files
    bad = (
        fb_path.read_text()
        + _line(
            "preference",
            {
                "preferred": {"states": [0, 99], "actions": [0, 0]},
                "rejected": {"states": [0], "actions": [0]},
            },
        )
        + "\n"
    )
    (tmp_path / "bad.jsonl").write_text(bad)
    assert (
        main(
            ["learn", str(mdp_path), str(tmp_path / "bad.jsonl"), "--out", str(tmp_path / "r.npz")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "bad.jsonl:6:" in err and "preferred.states" in err and "out of range" in err
    assert not (tmp_path / "r.npz").exists()


def test_learn_skip_invalid_reports_and_continues(small_files, tmp_path: Path, capsys) -> None:
    mdp_path, fb_path = small_files
    bad = (
        fb_path.read_text()
        + '{"kind": "oracle", "message": {"segment": {"states": [0], "actions": []}}}\n'
    )
    (tmp_path / "bad.jsonl").write_text(bad)
    assert (
        main(
            [
                "learn",
                str(mdp_path),
                str(tmp_path / "bad.jsonl"),
                "--out",
                str(tmp_path / "r.npz"),
                "--skip-invalid",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "bad.jsonl:6" in err and "reward" in err


def test_bad_solver_setting_is_refused(small_files, tmp_path: Path, capsys) -> None:
    mdp_path, fb_path = small_files
    assert (
        main(
            ["learn", str(mdp_path), str(fb_path), "--out", str(tmp_path / "r.npz"), "--l2", "-1"]
        )
        == 2
    )
    assert "l2" in capsys.readouterr().err


def test_module_entry_point_runs_example(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "feedback_irl_ros",
            "example",
            "--out",
            str(tmp_path),
            "--size",
            "5",
            "--preferences",
            "100",
            "--ratings",
            "40",
            "--oracle",
            "4",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    numbers = json.loads(proc.stdout.strip().splitlines()[-2])
    assert numbers["misprediction_error_all"] < numbers["misprediction_error_demos_only"]
    assert (tmp_path / "result.npz").exists() and (tmp_path / "feedback.jsonl").exists()
