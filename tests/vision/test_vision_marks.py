"""Target marks model: validation, editing, JSON round trip, bad files."""

import json

import pytest

from oaworkstation.measures.marks import Mark, MarksError, MarkSet, SyncPair


def _marks():
    return [
        Mark(target=1, frame=10, sensor="sonar", position=(1.234, -12.5), source="detected",
             refined=(1.236, -12.41), sigma=(0.004, 0.3), score=0.9, stamp_ns=123456789),
        Mark(target=1, frame=4, sensor="left", position=(300.0, 200.5), refined=(300.4, 200.1), sigma=(0.3, 0.3)),
        Mark(target=2, frame=4, sensor="right", position=(250.0, 201.0), fan_pixel=None),
        Mark(target=3, frame=11, sensor="sonar", position=(1.5, 3.0), fan_pixel=(412.0, 388.5)),
    ]


def test_round_trip(tmp_path):
    ms = MarkSet(_marks(), pairs=[SyncPair(4, 10, 0.012, 0)], meta={"detector": "test"})
    path = tmp_path / "marks.json"
    ms.save(path)
    assert not (tmp_path / "marks.json.part").exists()
    back = MarkSet.load(path)
    assert sorted(back.marks, key=lambda m: m.key) == sorted(ms.marks, key=lambda m: m.key)
    assert back.pairs == ms.pairs and back.meta == {"detector": "test"}
    sonar = back.get("sonar", 10, 1)
    assert sonar.range_m == pytest.approx(1.236) and sonar.azimuth_deg == pytest.approx(-12.41)
    assert back.get("sonar", 11, 3).fan_pixel == (412.0, 388.5)
    assert back.get("left", 4, 1).confirmed and not sonar.confirmed


def test_editing_and_observers():
    ms = MarkSet(_marks())
    seen = []
    ms.subscribe(lambda s: seen.append(len(s)))
    ms.add(Mark(target=1, frame=10, sensor="sonar", position=(1.3, -12.0)))  # replaces same key
    assert len(ms) == 4 and ms.get("sonar", 10, 1).position == (1.3, -12.0)
    assert ms.remove("right", 4, 2) and not ms.remove("right", 4, 2)
    c = ms.confirm("sonar", 11, 3, new_target=5)
    assert c.confirmed and c.target == 5 and ms.get("sonar", 11, 3) is None
    assert ms.targets() == [1, 5]
    assert seen == [4, 3, 3]
    assert sorted(m.key for m in ms.select(sensor="sonar", confirmed=True)) == [("sonar", 10, 1), ("sonar", 11, 5)]
    assert ms.select(sensor="sonar", confirmed=False) == []
    with pytest.raises(MarksError):
        ms.confirm("left", 99, 1)
    with pytest.raises(MarksError, match="image mark"):
        ms.get("left", 4, 1).range_m


@pytest.mark.parametrize("kwargs, msg", [
    (dict(target=-1, frame=0, sensor="left", position=(1, 2)), "target"),
    (dict(target=1, frame=0, sensor="camera", position=(1, 2)), "sensor"),
    (dict(target=1, frame=0, sensor="left", position=(1, float("nan"))), "position"),
    (dict(target=1, frame=0, sensor="sonar", position=(-1, 2)), "range"),
    (dict(target=1, frame=0, sensor="left", position=(1, 2), sigma=(0, 1)), "sigma"),
    (dict(target=1, frame=0, sensor="left", position=(1, 2), source="guessed"), "source"),
])
def test_bad_marks(kwargs, msg):
    with pytest.raises(MarksError, match=msg):
        Mark(**kwargs)


def test_bad_files_name_the_mark(tmp_path):
    p = tmp_path / "marks.json"
    p.write_text("{not json")
    with pytest.raises(MarksError, match="not valid JSON"):
        MarkSet.load(p)
    good = MarkSet(_marks()).to_dict()
    bad = json.loads(json.dumps(good))
    del bad["marks"][2]["pixel"]
    p.write_text(json.dumps(bad))
    with pytest.raises(MarksError, match=r"marks\[2\].*pixel"):
        MarkSet.load(p)
    dup = json.loads(json.dumps(good))
    dup["marks"].append(dup["marks"][0])
    p.write_text(json.dumps(dup))
    with pytest.raises(MarksError, match="duplicate"):
        MarkSet.load(p)
    newer = dict(good, schema_version=99)
    p.write_text(json.dumps(newer))
    with pytest.raises(MarksError, match="schema_version"):
        MarkSet.load(p)
    assert len(MarkSet.load_or_empty(tmp_path / "none.json")) == 0
