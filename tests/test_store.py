"""Snapshots on disk (issue 25): zarr stores written chunk by chunk and atomically, opened lazily."""
from __future__ import annotations

import sys
import tracemalloc

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")          # the test extra installs it: these run in the default suite

from kncontrol import Snapshots, StoreVersionError, sample_snapshots, sample_trajectories  # noqa: E402
from kncontrol.data import LazySnapshots, store  # noqa: E402
from models import cstr  # noqa: E402


@pytest.fixture(scope="module")
def pair():
    return cstr.plant(), cstr.policy_family(2)


def test_save_open_round_trip_keeps_arrays_hash_and_provenance(tmp_path, pair):
    p, f = pair
    s = sample_trajectories(p, f, n_orbits=7, steps=9, seed=2)        # with an orbit index
    path = s.save(tmp_path / "orbits", format="zarr", chunk=20)
    assert path.name == "orbits.zarr" and path.is_dir()
    lazy = Snapshots.open(path)
    assert isinstance(lazy, LazySnapshots) and lazy.row_chunks == (20, 20, 20, 3)
    assert lazy.data_hash() == s.data_hash() == lazy.verify_hash()
    assert lazy.meta == s.meta and lazy.kind == s.kind and lazy.family.to_dict() == f.to_dict()
    back = lazy.compute()
    for k in ("x", "v", "a", "y", "orbit"):
        np.testing.assert_array_equal(getattr(back, k), getattr(s, k))
    assert [o.index for o in back.orbits()] == list(range(7))
    # the npz format carries the version too, and opens in memory
    npz = Snapshots.open(s.save(tmp_path / "orbits"))
    assert not npz.lazy and npz.data_hash() == s.data_hash()
    with np.load(tmp_path / "orbits.npz") as fh:
        assert int(fh[store.VERSION_KEY]) == store.FORMAT_VERSION


def test_sampling_to_disk_gives_the_in_memory_rows_one_chunk_at_a_time(tmp_path, pair):
    p, f = pair
    n, chunk = 40_000, 2_000
    sample_snapshots(p, f, 100, seed=5, out=tmp_path / "warm", chunk=50)      # imports (zarr, dask) done once
    tracemalloc.start()
    s = sample_snapshots(p, f, n, seed=5)
    in_memory_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    tracemalloc.start()
    lazy = sample_snapshots(p, f, n, seed=5, out=tmp_path / "big", chunk=chunk)
    chunked_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert lazy.data_hash() == s.data_hash() == lazy.verify_hash() and lazy.meta == s.meta
    assert lazy.row_chunks == (chunk,) * (n // chunk)
    # all rows are 7 float64 columns: the in-memory call holds them (and more); the chunked one holds one
    # chunk's rows and its temporaries, a fixed amount whatever n (40 000 rows: 0.75 MB measured)
    rows_bytes = n * 7 * 8
    assert in_memory_peak > rows_bytes
    assert chunked_peak < rows_bytes / 2, (chunked_peak, rows_bytes)


@pytest.mark.parametrize("when", ["sampling", "hashing"])
def test_an_interrupted_chunked_write_leaves_nothing_that_opens(tmp_path, pair, monkeypatch, when):
    p, f = pair
    old = sample_snapshots(p, f, 500, seed=9, out=tmp_path / "data", chunk=100)      # a store already there
    calls = {"n": 0}
    if when == "sampling":
        step = type(p).step_unchecked

        def interrupted(self, X, A):
            calls["n"] += 1
            if calls["n"] == 3:                  # the third chunk of five
                raise KeyboardInterrupt
            return step(self, X, A)

        monkeypatch.setattr(type(p), "step_unchecked", interrupted)
    else:
        def interrupted(self):
            raise KeyboardInterrupt

        monkeypatch.setattr(store.ChunkWriter, "_hash", interrupted)
    for target in ("data", "fresh"):
        calls["n"] = 0
        with pytest.raises(KeyboardInterrupt):
            sample_snapshots(p, f, 500, seed=10, out=tmp_path / target, chunk=100)
    # no temporary folder is left, the new target does not exist, the old store is untouched
    assert sorted(q.name for q in tmp_path.iterdir()) == ["data.zarr"]
    with pytest.raises(FileNotFoundError, match="fresh.zarr"):
        Snapshots.open(tmp_path / "fresh.zarr")
    again = Snapshots.open(tmp_path / "data.zarr")
    assert again.data_hash() == old.data_hash() == again.verify_hash()


def test_a_half_written_folder_is_not_a_store(tmp_path, pair):
    """What an interrupted write would leave if it were not removed: arrays without the version attribute."""
    p, f = pair
    w = store.ChunkWriter(tmp_path / "half", 10, {"x": (2, "f8")}, chunk=5)
    w.write(0, x=np.ones((5, 2)))
    with pytest.raises(ValueError, match="not a finished kncontrol snapshot store"):
        Snapshots.open(w.tmp)
    w.abort()
    assert not w.tmp.exists()
    # a store that lost a chunk later (zarr would read it as the fill value) is refused, naming the array
    path = sample_snapshots(p, f, 30, seed=0, out=tmp_path / "damaged", chunk=10)
    import shutil

    shutil.rmtree(path.path / "y" / "c" / "1")
    with pytest.raises(ValueError, match=r"damaged: its array 'y' has 2 of its 3 chunks"):
        Snapshots.open(path.path)


def test_a_store_of_another_version_is_refused(tmp_path, pair):
    p, f = pair
    path = sample_snapshots(p, f, 50, seed=1).save(tmp_path / "v", format="zarr")
    zarr.open_group(str(path), mode="r+").attrs[store.VERSION_KEY] = 99
    with pytest.raises(StoreVersionError, match=r"v\.zarr: snapshot store format version 99, but this kncontrol "
                                                r"reads version 1") as info:
        Snapshots.open(path)
    assert isinstance(info.value, ValueError) and (info.value.expected, info.value.found) == (1, 99)
    s = sample_snapshots(p, f, 20, seed=1)
    np.savez(tmp_path / "old.npz", x=s.x, v=s.v, a=s.a, y=s.y, kind=s.kind, meta="{}", **{store.VERSION_KEY: 2})
    with pytest.raises(StoreVersionError, match="old.npz: snapshot store format version 2"):
        Snapshots.load(tmp_path / "old.npz")


def test_bad_arguments_are_named(tmp_path, pair):
    p, f = pair
    s = sample_snapshots(p, f, 30, seed=0)
    with pytest.raises(ValueError, match=r"format must be one of \('npz', 'zarr'\); got 'hdf5'"):
        s.save(tmp_path / "a", format="hdf5")
    with pytest.raises(ValueError, match="chunk must be"):
        s.save(tmp_path / "a", format="zarr", chunk=0)
    with pytest.raises(TypeError, match="chunk must be a positive integer number of rows; got 1.5"):
        sample_snapshots(p, f, 30, out=tmp_path / "b", chunk=1.5)
    with pytest.raises(TypeError, match="chunk is for format='zarr'"):
        s.save(tmp_path / "a", chunk=10)
    (tmp_path / "mine.zarr").mkdir()
    (tmp_path / "mine.zarr" / "keep.txt").write_text("a user's folder")
    with pytest.raises(FileExistsError, match="mine.zarr exists and is not a kncontrol snapshot store"):
        s.save(tmp_path / "mine", format="zarr")
    assert (tmp_path / "mine.zarr" / "keep.txt").read_text() == "a user's folder"
    with pytest.raises(ValueError, match="not a finished kncontrol snapshot store"):
        Snapshots.open(tmp_path / "mine.zarr")
    lazy = Snapshots.open(s.save(tmp_path / "c", format="zarr"))
    with pytest.raises(TypeError, match="fill_distance needs the snapshots in memory"):
        lazy.fill_distance()


def test_without_zarr_the_error_names_the_extra(tmp_path, pair, monkeypatch):
    p, f = pair
    monkeypatch.setitem(sys.modules, "zarr", None)
    with pytest.raises(ImportError, match=r"pip install 'kncontrol\[store\]'"):
        sample_snapshots(p, f, 30, out=tmp_path / "z")
