"""`oaw calibrate`: outputs with their keys, the report, --install, and bad input (exit 2, nothing written)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from oaworkstation.calibration.observations import SonarView
from oaworkstation.calibration.replica import make_replica
from oaworkstation.cli import main

KEYS = {"parameters", "sigma0", "dof", "chi2_test_passed", "correlation", "observations", "warnings", "convention",
        "sonar_to_camera_opencv", "source", "variance_components", "variance_components_used",
        "variance_components_note", "clock_offset", "plate_onsets"}


@pytest.fixture
def calib(tmp_path, monkeypatch):
    d = tmp_path / "calib"
    monkeypatch.setenv("OAW_CALIB_DIR", str(d))
    return d


def _csv(tmp_path: Path, seed=2, convention="opencv", gross=0.0) -> Path:
    p = tmp_path / f"obs_{seed}_{convention}.csv"
    make_replica(seed, 4, convention=convention, gross_error_sigmas=gross).observations.write_csv(p)
    return p


def test_calibrate_csv_writes_everything(tmp_path, calib, capsys):
    obs = _csv(tmp_path, gross=10.0)
    out = tmp_path / "res" / "nested"
    assert main(["calibrate", str(obs), "--out", str(out), "--install"]) == 0
    js = json.loads((out / "calibration.json").read_text())
    assert set(js) == KEYS
    assert list(js["parameters"]) == ["tx_m", "ty_m", "tz_m", "omega_deg", "phi_deg", "kappa_deg", "scale"]
    assert all(set(v) == {"value", "std"} for v in js["parameters"].values())
    assert js["dof"] == 2 * 19 - 7 and len(js["observations"]) == 20
    assert sum(o["rejected"] for o in js["observations"]) == 1
    assert np.array(js["correlation"]).shape == (7, 7)
    assert "OpenCV" in js["convention"]
    assert (out / "report.pdf").read_bytes()[:5] == b"%PDF-"
    html = (out / "report.html").read_text()
    assert "X_OS" in html and "Table 4" in html and "rejected frame" in html
    assert not re.search(r'(src|href)="(?!data:)', html)  # self-contained
    assert html.count("data:image/png;base64,") >= 3
    assert not list(out.glob("*.part")) and not list(out.parent.glob(".oaw-calibrate-*"))
    copy = json.loads((calib / "opto_acoustic.json").read_text())
    assert copy["parameters"] == js["parameters"]
    assert np.array(copy["sonar_to_camera_opencv"]["matrix"]).shape == (4, 4)
    assert "X_OS" in capsys.readouterr().out


def test_calibrate_photogrammetric_and_options(tmp_path, calib):
    obs = _csv(tmp_path, seed=3, convention="photogrammetric")
    out = tmp_path / "ph"
    args = ["calibrate", str(obs), "--out", str(out), "--camera-frame", "photogrammetric", "--sigma-range", "0.005",
            "--sigma-azimuth-deg", "0.4", "--sigma-xyz", "0.004", "--vertical-aperture-deg", "20", "--fix-scale"]
    assert main(args + ["--install"]) == 0
    js = json.loads((out / "calibration.json").read_text())
    assert js["parameters"]["omega_deg"]["value"] < -70
    assert js["parameters"]["scale"] == {"value": 1.0, "std": 0.0}
    assert js["dof"] == 2 * 20 - 6 and "photogrammetric" in js["convention"]
    copy = json.loads((calib / "opto_acoustic.json").read_text())
    assert copy["sonar_to_camera_opencv"]["omega_deg"] == pytest.approx(
        js["parameters"]["omega_deg"]["value"] + 180, abs=1e-6)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("azimuth_deg,", "az,", 1), "missing column(s) azimuth_deg"),
    (lambda t: t.replace(t.splitlines()[3].split(",")[4], "NaN", 1), "row 3 (line 4)"),
    (lambda t: t + t.splitlines()[5] + "\n", "duplicate of row 5"),
    (lambda t: "\n".join(ln for ln in t.splitlines() if ln.split(",")[1] not in ("4", "5")) + "\n",
     "distinct target"),
    (lambda t: "\n".join(t.splitlines()[:6]) + "\n", "degrees of freedom"),
    (lambda t: t.replace("\n1,", "\n,", 1), "the frame is empty"),
])
def test_bad_csv_exit_2_and_nothing_written(tmp_path, calib, capsys, edit, message):
    obs = _csv(tmp_path)
    obs.write_text(edit(obs.read_text()))
    out = tmp_path / "never"
    assert main(["calibrate", str(obs), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(obs) in err
    assert not out.exists() and not calib.exists()
    assert not list(tmp_path.glob(".oaw-calibrate-*"))


def _exit_status(argv: list[str]) -> int:
    """main()'s status; a value refused by its argument type exits 2 from the parser."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


def test_usage_errors_exit_2(tmp_path, calib, capsys):
    obs = _csv(tmp_path)
    assert _exit_status(["calibrate", "--out", str(tmp_path / "x")]) == 2
    assert _exit_status(["calibrate", str(obs), "--session", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert _exit_status(["calibrate", str(obs), "--out", str(tmp_path / "x"), "--sigma-range", "-1"]) == 2
    assert _exit_status(["calibrate", str(obs), "--out", str(tmp_path / "x"), "--vertical-aperture-deg", "0"]) == 2
    (tmp_path / "afile").write_text("x")
    assert _exit_status(["calibrate", str(obs), "--out", str(tmp_path / "afile")]) == 2
    assert _exit_status(["calibrate", "--session", str(tmp_path / "nosuch"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "exactly one" in err and "--sigma-range" in err and "no such folder" in err
    assert not (tmp_path / "x").exists()


def test_session_that_is_not_a_session_is_a_clear_error(tmp_path, calib, capsys):
    """--session on a folder without session.json: exit 2, the file named, nothing written."""
    (tmp_path / "sess").mkdir()
    assert main(["calibrate", "--session", str(tmp_path / "sess"), "--out", str(tmp_path / "o")]) == 2
    assert "session.json" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert not calib.exists() or not any(calib.iterdir())  # nothing installed either


def test_without_install_nothing_is_written_outside_out(tmp_path, calib, monkeypatch):
    """Outputs go where the user says: no --install, no file in the user's calibration folder."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    obs = _csv(tmp_path, seed=4)
    assert main(["calibrate", str(obs), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "calibration.json").is_file()
    assert not calib.exists() and not (tmp_path / "config").exists()


def test_report_draws_sonar_views(tmp_path):
    from oaworkstation.calibration.adjustment import solve
    from oaworkstation.calibration.report import write_report

    rep = make_replica(8, 4)
    res = solve(rep.observations)
    views = []
    for f in (1, 2, 3, 4):
        img = np.random.default_rng(f).random((500, 256)).astype(np.float32) * 0.2
        marks = {o.target: (o.range_m, o.azimuth_deg) for o in rep.observations.observations if o.frame == f}
        views.append(SonarView(f, img, np.linspace(-65, 65, 256), 0.004, marks, title=f"ping of frame {f}"))
    html, pdf = write_report(res, tmp_path, sonar_views=views)
    text = html.read_text()
    assert text.count("data:image/png;base64,") == 3 and pdf.stat().st_size > 10000
    # summary + correlation + residuals + one page of four views + rejections/warnings/observations
    data = pdf.read_bytes()
    assert data.count(b"/Type /Page") - data.count(b"/Type /Pages") >= 5
