"""Settings schema and store; the session manifest and reader; `oaw simulate` ground truth."""

import json
import subprocess
import sys

import pytest

from oaworkstation.cli import main
from oaworkstation.recording.session import Session, SessionError, SessionWriter
from oaworkstation.settings import Param, Settings, SettingsError, lookup, schema


def test_every_module_declares_typed_parameters():
    sections = schema()
    for name in ("sim", "sonar", "camera", "vehicle", "recording", "calibration", "display"):
        assert name in sections, name
        for p in sections[name].params:
            assert p.description, f"{name}.{p.name} has no description"
            p.validate(p.default, f"{name}.{p.name}")  # every default is valid


def test_validation_names_the_key():
    p = Param("range_m", float, 2.0, "range", "m", 0.1, 120.0)
    assert p.validate("3.5") == 3.5
    with pytest.raises(SettingsError, match="sonar.range_m: 500.0 is above the maximum 120.0 m"):
        lookup("sonar.range_m").validate(500, "sonar.range_m")
    with pytest.raises(SettingsError, match="not a valid int"):
        lookup("sonar.beams").validate("many", "sonar.beams")
    with pytest.raises(SettingsError, match="not one of 256, 512"):
        lookup("sonar.beams").validate(300, "sonar.beams")
    with pytest.raises(SettingsError, match="not a valid float"):
        lookup("sonar.range_m").validate(float("nan"), "sonar.range_m")
    with pytest.raises(SettingsError, match="unknown setting in \\[sonar\\]"):
        lookup("sonar.colour")
    assert lookup("calibration.fix_scale").validate("yes") is True


def test_defaults_file_overrides_and_observers(tmp_path):
    f = tmp_path / "rov.toml"
    f.write_text('[sonar]\nhost = "192.0.2.10"\nrange_m = 5\n[camera]\nbackend = "uvc"\n')
    s = Settings.load(f, overrides=["sonar.range_m=7.5"])
    assert s["sonar.host"] == "192.0.2.10" and s["camera.backend"] == "uvc"
    assert s["sonar.range_m"] == 7.5 and s["sonar.port"] == 52100
    seen = []
    unsubscribe = s.subscribe(lambda k, v: seen.append((k, v)))
    s.set("sonar.gain_percent", 60)
    unsubscribe()
    s.set("sonar.gain_percent", 70)
    assert seen == [("sonar.gain_percent", 60.0)]
    out = tmp_path / "saved.json"
    s.save(out)
    again = Settings.load(out)
    assert again.to_dict() == s.to_dict()


def test_bad_settings_file_is_all_or_nothing(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"sonar": {"range_m": 3.0, "beams": 300}}))
    s = Settings()
    with pytest.raises(SettingsError, match=r"sonar.beams \(in .*bad.json\)"):
        s.update_from_file(f)
    assert s["sonar.range_m"] == 2.0  # nothing applied
    f.write_text("{not json")
    with pytest.raises(SettingsError, match="bad.json: not valid"):
        s.update_from_file(f)
    with pytest.raises(SettingsError, match="expected KEY=VALUE"):
        Settings.load(overrides=["sonar.range_m"])


def test_session_manifest_round_trip(tmp_path):
    w = SessionWriter(tmp_path / "s1", source="live", calibration={"file": "calib/x.json"})
    w.add_sensor("sonar", "sonar", {"log": "sonar/sonar.oculus"}, rate_hz=15)
    w.finish()
    s = Session(tmp_path / "s1")
    assert s.manifest["schema_version"] == 1 and s.manifest["software"]["name"] == "oaworkstation"
    assert s.has("sonar") and s.file("sonar", "log") == tmp_path / "s1" / "sonar/sonar.oculus"
    assert s.manifest["calibration"] == {"file": "calib/x.json"}
    assert s.time_s(s.epoch.monotonic_ns + 2_500_000_000) == pytest.approx(2.5)
    assert not s.is_simulated and s.ground_truth() is None
    with pytest.raises(SessionError, match="no 'tlog' file for sensor 'telemetry'"):
        s.file("telemetry", "tlog")
    with pytest.raises(SessionError, match="already exists"):
        SessionWriter(tmp_path / "s1")
    assert not list((tmp_path / "s1").glob("*.part"))


def test_session_reader_errors(tmp_path):
    with pytest.raises(SessionError, match="not a session"):
        Session(tmp_path)
    (tmp_path / "session.json").write_text(json.dumps({"schema_version": 99}))
    with pytest.raises(SessionError, match="newer than this software"):
        Session(tmp_path)
    (tmp_path / "session.json").write_text("{")
    with pytest.raises(SessionError, match="unreadable manifest"):
        Session(tmp_path)


def test_simulate_ground_truth_only(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", str(out), "--preset", "pool-calibration", "--duration", "30", "--seed", "4",
                 "--sensors", "none"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["sensors"] == ["ground_truth"]
    s = Session(out)
    gt = s.ground_truth()
    assert s.is_simulated and gt["seed"] == 4 and len(gt["cylinders"]) == 5
    assert set(gt["sonar_to_camera"]) >= {"matrix", "omega_deg", "phi_deg", "kappa_deg", "translation_m", "scale"}
    assert set(gt["camera"]) >= {"left", "right", "rotation", "translation_m"}
    ts, c2w = s.ground_truth_trajectory()
    assert c2w.shape[1:] == (4, 4) and ts[-1] == pytest.approx(30, abs=0.011)
    # a second run refuses to overwrite, exit status 2
    assert main(["simulate", str(out), "--sensors", "none"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["simulate", str(out), "--sensors", "lidar"]) == 2
    assert main(["simulate", str(tmp_path / "x"), "--duration", "-1", "--sensors", "none"]) == 2


def test_console_script_help_and_version():
    out = subprocess.run([sys.executable, "-m", "oaworkstation", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "0.1.0"
    out = subprocess.run([sys.executable, "-m", "oaworkstation", "simulate", "--help"], capture_output=True,
                         text=True)
    assert out.returncode == 0 and "--preset" in out.stdout


def test_simulated_session_names_its_calibration(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", str(out), "--duration", "2", "--sensors", "stereo", "--stereo-rate", "2"]) == 0
    s = Session(out)
    cal = s.manifest["calibration"]
    assert cal["stereo"] == "stereo/calibration.json" and (out / cal["stereo"]).is_file()
    assert len(s.stereo()) == 4
