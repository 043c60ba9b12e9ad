"""OBS.csv reading and the checks that make `oaw calibrate` refuse bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oaworkstation.calibration.observations import ObservationError, ObservationSet, observations_from_arrays
from oaworkstation.calibration.replica import make_replica

HEADER = "frame,target,range_m,azimuth_deg,x_m,y_m,z_m"


def _rows(n_frames: int = 4, n_targets: int = 5) -> list[str]:
    rep = make_replica(0, n_frames)
    out = []
    for o in rep.observations.observations:
        if int(o.target) <= n_targets:
            out.append(f"{o.frame},{o.target},{o.range_m},{o.azimuth_deg},{o.xyz_m[0]},{o.xyz_m[1]},{o.xyz_m[2]}")
    return out


def _write(tmp_path: Path, lines: list[str], header: str = HEADER) -> Path:
    p = tmp_path / "obs.csv"
    p.write_text("\n".join([header, *lines]) + "\n")
    return p


def test_read_csv_roundtrip(tmp_path):
    rep = make_replica(3, 4)
    p = tmp_path / "a.csv"
    rep.observations.write_csv(p)
    back = ObservationSet.read_csv(p)
    assert len(back) == 20 and back.convention == "opencv"
    for a, b in zip(rep.observations.observations, back.observations):
        assert (a.frame, a.target) == (b.frame, b.target)
        assert a.range_m == b.range_m and a.azimuth_deg == b.azimuth_deg and a.xyz_m == b.xyz_m
    assert isinstance(back.observations[0].frame, int)
    assert "row 1 (line 2)" in back.observations[0].source


def test_optional_sigma_columns(tmp_path):
    lines = [ln + (",0.01,,0.002" if i == 0 else ",,,") for i, ln in enumerate(_rows())]
    p = _write(tmp_path, lines, HEADER + ",sigma_range_m,sigma_azimuth_deg,sigma_xyz_m")
    s = ObservationSet.read_csv(p)
    assert s.observations[0].sigma_range_m == 0.01 and s.observations[0].sigma_azimuth_deg is None
    assert s.observations[0].sigma_xyz_m == 0.002 and s.observations[1].sigma_range_m is None
    arr = s.arrays(0.004, 0.3, 0.003)
    assert arr["sigma_range_m"][0] == 0.01 and arr["sigma_range_m"][1] == 0.004
    assert np.allclose(arr["cov_xyz_m2"][0], np.eye(3) * 0.002 ** 2)


@pytest.mark.parametrize("mutate, message", [
    (lambda h, r: (h.replace(",z_m", ""), [x.rsplit(",", 1)[0] for x in r]), "missing column(s) z_m"),
    (lambda h, r: (h, r[:3] + [r[3].replace(r[3].split(",")[2], "nan", 1)] + r[4:]), "row 4 (line 5): range_m"),
    (lambda h, r: (h, r[:6] + [",".join(r[6].split(",")[:4] + ["", "0.1", "1.0"])] + r[7:]),
     "row 7 (line 8): x_m is empty (frame"),
    (lambda h, r: (h, r + [r[2]]), "row 21 (line 22): duplicate of row 3"),
    (lambda h, r: (h, [",".join([""] + x.split(",")[1:]) if i == 5 else x for i, x in enumerate(r)]),
     "row 6 (line 7): the frame is empty"),
    (lambda h, r: (h, [x for x in r if x.split(",")[1] in ("1", "2", "3")]), "only 3 distinct target(s)"),
    (lambda h, r: (h, r[:6]), "6 observations give 5 degrees of freedom"),
    (lambda h, r: (h, r[:2] + ["1,9,abc,0,0,0,1"] + r[2:]), "row 3 (line 4): range_m is not a number"),
    (lambda h, r: (h, r[:2] + ["1,9,1.0,0,0,0"] + r[2:]), "row 3 (line 4): 6 fields"),
])
def test_bad_csv_names_the_row(tmp_path, mutate, message):
    header, rows = mutate(HEADER, _rows())
    p = _write(tmp_path, rows, header)
    with pytest.raises(ObservationError) as exc:
        ObservationSet.read_csv(p)
    assert message in str(exc.value)
    assert str(p) in str(exc.value) or "obs.csv" in str(exc.value)


def test_missing_and_empty_file(tmp_path):
    with pytest.raises(ObservationError, match="no such file"):
        ObservationSet.read_csv(tmp_path / "nope.csv")
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(ObservationError, match="empty"):
        ObservationSet.read_csv(tmp_path / "e.csv")
    (tmp_path / "h.csv").write_text(HEADER + "\n")
    with pytest.raises(ObservationError, match="no data rows"):
        ObservationSet.read_csv(tmp_path / "h.csv")


def test_unknown_frame_of_a_session():
    rep = make_replica(1, 4)
    s = rep.observations
    s.frames = {1: {}, 2: {}, 3: {}}  # the session knows frames 1-3 only
    with pytest.raises(ObservationError, match="unknown frame 4"):
        s.validate()


def test_dof_rule_counts_the_parameters():
    s = observations_from_arrays([1, 1, 1, 1, 2, 2, 2], [1, 2, 3, 4, 1, 2, 3], [1.5] * 7, [0, 5, 10, -5, 0, 5, 10],
                                 np.tile([0.0, 0.1, 1.5], (7, 1)))
    s.validate(n_parameters=7)  # 2 * 7 - 7 = 7 degrees of freedom: enough
    six = s.subset([True] * 6 + [False])
    with pytest.raises(ObservationError, match="6 observations give 5 degrees of freedom"):
        six.validate(n_parameters=7)
    with pytest.raises(ObservationError, match="6 observations give 6 degrees of freedom"):
        six.validate(n_parameters=6)  # fixed scale


def test_to_convention_flips_y_and_z():
    rep = make_replica(1, 4)
    ph = rep.observations.to_convention("photogrammetric")
    a, b = rep.observations.observations[0], ph.observations[0]
    assert b.xyz_m == (a.xyz_m[0], -a.xyz_m[1], -a.xyz_m[2])
    assert ph.to_convention("opencv").observations[0].xyz_m == a.xyz_m
