"""The pool's textures on disk: what is read back is what would be built, and a bad file costs only time."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.sim import plate_texture, texture_store
from oaworkstation.sim.world import make_pool_world


@pytest.fixture
def store_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("OAW_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(plate_texture, "_CACHE", {})
    return tmp_path / "textures"


@pytest.fixture(scope="module")
def world():
    return make_pool_world(seed=3)


def _counting(make):
    calls = []

    def counted(world, px_per_m):
        calls.append(px_per_m)
        return make(world, px_per_m)
    return counted, calls


def test_textures_read_back_equal_fresh_builds_and_are_not_built_twice(store_dir, world, monkeypatch):
    for kind, make, cls in (("plate", plate_texture.make_plate_texture, plate_texture.PlanarTexture),
                            ("floor", plate_texture.make_floor_texture, plate_texture.PlanarTexture),
                            ("walls", plate_texture.make_wall_texture, plate_texture.WallStrip)):
        counted, calls = _counting(make)
        first = plate_texture._cached(kind, world, 300.0, counted, cls)
        assert len(calls) == 1 and len(list(store_dir.glob(f"{kind}-*.npz"))) == 1
        plate_texture._CACHE.clear()  # a new process: only the disk copy is left
        again = plate_texture._cached(kind, world, 300.0, counted, cls)
        assert len(calls) == 1, f"{kind}: built again although stored"
        fresh = make(world, 300.0)
        assert type(again) is cls and again.bgr.dtype == np.uint8
        assert np.array_equal(again.bgr, fresh.bgr) and np.array_equal(first.bgr, fresh.bgr)
        for f in ("px_per_m", "origin_world_xy", "starts_m", "lengths_m", "height_m"):
            if hasattr(fresh, f):
                assert getattr(again, f) == getattr(fresh, f), (kind, f)
    # another world (seed) or density is another file
    plate_texture._cached("floor", make_pool_world(seed=4), 300.0, plate_texture.make_floor_texture,
                          plate_texture.PlanarTexture)
    plate_texture._cached("floor", world, 250.0, plate_texture.make_floor_texture, plate_texture.PlanarTexture)
    assert len(list(store_dir.glob("floor-*.npz"))) == 3


def test_a_cut_file_is_rebuilt_and_replaced(store_dir, world):
    made = plate_texture._cached("floor", world, 200.0, plate_texture.make_floor_texture, plate_texture.PlanarTexture)
    (path,) = store_dir.glob("floor-*.npz")
    path.write_bytes(path.read_bytes()[:1000])
    plate_texture._CACHE.clear()
    counted, calls = _counting(plate_texture.make_floor_texture)
    again = plate_texture._cached("floor", world, 200.0, counted, plate_texture.PlanarTexture)
    assert calls == [200.0] and np.array_equal(again.bgr, made.bgr)
    plate_texture._CACHE.clear()
    assert texture_store.load("floor", ("x",), plate_texture.PlanarTexture) is None
    assert np.array_equal(plate_texture._cached("floor", world, 200.0, counted, plate_texture.PlanarTexture).bgr,
                          made.bgr) and calls == [200.0]  # the replaced file reads back
    assert not list(store_dir.glob(".*"))  # no temporary file left behind


def test_changed_drawing_code_makes_new_files(store_dir, world, monkeypatch):
    plate_texture._cached("floor", world, 200.0, plate_texture.make_floor_texture, plate_texture.PlanarTexture)
    monkeypatch.setattr(texture_store, "fingerprint", lambda sources: "another version of the drawing code")
    plate_texture._CACHE.clear()
    counted, calls = _counting(plate_texture.make_floor_texture)
    plate_texture._cached("floor", world, 200.0, counted, plate_texture.PlanarTexture)
    assert calls == [200.0] and len(list(store_dir.glob("floor-*.npz"))) == 2


def test_empty_cache_dir_turns_the_disk_cache_off_and_old_files_go(tmp_path, monkeypatch, world):
    monkeypatch.setattr(plate_texture, "_CACHE", {})
    monkeypatch.setenv("OAW_CACHE_DIR", "")
    assert texture_store.texture_dir() is None
    plate_texture._cached("floor", world, 100.0, plate_texture.make_floor_texture, plate_texture.PlanarTexture)
    assert not list(tmp_path.rglob("*.npz"))
    monkeypatch.setenv("OAW_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(texture_store, "MAX_FILES", 2)
    for ppm in (100.0, 110.0, 120.0, 130.0):
        plate_texture._cached("floor", world, ppm, plate_texture.make_floor_texture, plate_texture.PlanarTexture)
    assert len(list((tmp_path / "textures").glob("floor-*.npz"))) == 2


def test_unreadable_drawing_code_keeps_off_the_disk(store_dir, world, monkeypatch, tmp_path):
    """A frozen install has no .py files to hash: the texture is built, never stored or read."""
    texture_store.fingerprint.cache_clear()
    assert texture_store.fingerprint((str(tmp_path / "absent.py"),)) is None
    monkeypatch.setattr(plate_texture, "_DRAWING_SOURCES", (str(tmp_path / "absent.py"),))
    counted, calls = _counting(plate_texture.make_floor_texture)
    made = plate_texture._cached("floor", world, 200.0, counted, plate_texture.PlanarTexture)
    assert calls == [200.0] and made.bgr.dtype == np.uint8
    assert not store_dir.exists() or not list(store_dir.iterdir())
