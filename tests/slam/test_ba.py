"""`oaw ba` on real BAL problems: Ceres' reference costs, and its bad-input behaviour."""

from __future__ import annotations

import bz2
import json

import numpy as np
import pytest

from oaworkstation.slam.bal import BALFormatError, read_bal
from oaworkstation.slam.bal_solver import solve_bal

# shared/data/bal/README.md: Ceres 2.2 reference (initial, final) costs.
REFERENCES = {
    "problem-49-7776-pre.txt.bz2": (8.509125e05, 1.334432e04),
    "problem-21-11315-pre.txt.bz2": (4.413239e06, 3.037865e04),
}


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_oaw_ba_reaches_ceres_reference(shared_data, oaw, capsys, name):
    initial_ref, final_ref = REFERENCES[name]
    assert oaw("oaworkstation.commands.ba", ["ba", str(shared_data / "bal" / name)]) == 0
    line = capsys.readouterr().out.strip().splitlines()
    assert len(line) == 1
    result = json.loads(line[0])
    assert set(result) == {"cameras", "points", "observations", "initial_cost", "final_cost", "iterations",
                           "seconds"}
    problem = read_bal(shared_data / "bal" / name)
    assert (result["cameras"], result["points"], result["observations"]) == (
        problem.n_cameras, problem.n_points, problem.n_observations)
    assert abs(result["initial_cost"] - initial_ref) / initial_ref < 1e-6
    assert abs(result["final_cost"] - final_ref) / final_ref < 1e-3
    assert result["iterations"] >= 1 and result["seconds"] > 0


def test_solution_cost_matches_independent_bal_model(shared_data):
    """The solver's final cost is BAL's own model evaluated (in numpy) on the returned parameters."""
    problem = read_bal(shared_data / "bal" / "problem-49-7776-pre.txt.bz2")
    assert problem.cost() == pytest.approx(8.509125e05, rel=1e-6)
    solution = solve_bal(problem)
    assert problem.cost(solution.cameras, solution.points) == pytest.approx(solution.final_cost, rel=1e-9)
    assert solution.final_cost < problem.cost()


def test_tiny_problem_converges(shared_data):
    problem = read_bal(shared_data / "bal" / "dubrovnik-3-7-pre.txt")
    solution = solve_bal(problem)
    assert solution.final_cost < 1e-3 * solution.initial_cost
    assert problem.cost(solution.cameras, solution.points) == pytest.approx(solution.final_cost, rel=1e-6)


def _check_bad(oaw, capsys, path, fragment):
    assert oaw("oaworkstation.commands.ba", ["ba", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and fragment in err[0]


def test_bad_header_exit_2(tmp_path, oaw, capsys, shared_data):
    text = (shared_data / "bal" / "dubrovnik-3-7-pre.txt").read_text().splitlines()
    bad = tmp_path / "bad_header.txt"
    bad.write_text("3 seven 19\n" + "\n".join(text[1:]) + "\n")
    _check_bad(oaw, capsys, bad, "bad header")


def test_truncated_bz2_exit_2(tmp_path, oaw, capsys, shared_data):
    text = (shared_data / "bal" / "dubrovnik-3-7-pre.txt").read_text()
    cut = tmp_path / "truncated.txt.bz2"
    cut.write_bytes(bz2.compress(text[: len(text) // 2].encode()))
    _check_bad(oaw, capsys, cut, "truncated")


def test_corrupt_bz2_and_missing_file_exit_2(tmp_path, oaw, capsys):
    corrupt = tmp_path / "corrupt.txt.bz2"
    corrupt.write_bytes(b"BZh9 not really bzip2")
    _check_bad(oaw, capsys, corrupt, "cannot read")
    _check_bad(oaw, capsys, tmp_path / "absent.txt", "no such file")


def test_index_out_of_range_named(tmp_path, shared_data):
    lines = (shared_data / "bal" / "dubrovnik-3-7-pre.txt").read_text().splitlines()
    first = next(i for i in range(1, len(lines)) if lines[i].strip())
    fields = lines[first].split()
    lines[first] = " ".join(["9"] + fields[1:])
    bad = tmp_path / "bad_index.txt"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(BALFormatError, match="observation 1: camera index 9"):
        read_bal(bad)


def test_behind_camera_observations_are_kept(shared_data):
    """Ladybug-49 has observations behind their camera in BAL's model; the cost must still count them."""
    problem = read_bal(shared_data / "bal" / "problem-49-7776-pre.txt.bz2")
    residuals = problem.residuals()
    assert np.isfinite(residuals).all()
    solution = solve_bal(problem, max_iterations=1)
    assert solution.initial_cost == pytest.approx(problem.cost(), rel=1e-9)
