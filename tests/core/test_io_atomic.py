"""Atomic outputs: one file, a transaction of several, stale temporaries, same-file checks."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mlsbrn_geo import io_atomic
from mlsbrn_geo.errors import OutputError
from mlsbrn_geo.io_atomic import OutputTransaction, atomic_path, check_outputs, clean_stale_temporaries


def _write(path, text):
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(text)


def test_transaction_puts_all_in_place_at_the_end(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    with OutputTransaction(overwrite=True) as tx:
        _write(a, "new a")
        assert a.read_text() == "old a"  # nothing in place before the commit
        _write(b, "new b")
        assert not b.exists()
    assert a.read_text() == "new a" and b.read_text() == "new b"
    assert sorted(p.name for p in tx.committed) == ["a.txt", "b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_failed_transaction_keeps_every_old_file(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError):
        with OutputTransaction(overwrite=True):
            _write(a, "new a")
            _write(b, "new b")
            raise RuntimeError("a later step failed")
    assert a.read_text() == "old a" and b.read_text() == "old b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_commit_rolls_back_when_a_rename_fails(tmp_path, monkeypatch):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    b.write_text("old b")
    real, calls = os.replace, []

    def replace(src, dst):
        if ".part" in os.fspath(src):
            calls.append(src)
            if len(calls) == 2:
                raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(io_atomic.os, "replace", replace)
    with pytest.raises(OutputError, match="old files are kept"):
        with OutputTransaction(overwrite=True):
            _write(a, "new a")
            _write(b, "new b")
    assert a.read_text() == "old a" and b.read_text() == "old b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_create_only_without_overwrite(tmp_path):
    a = tmp_path / "a.txt"
    tx = OutputTransaction(overwrite=False)
    with pytest.raises(OutputError, match="created by someone else"):
        with tx:
            with atomic_path(a) as tmp:
                tmp.write_text("mine")
            a.write_text("theirs")  # another run wrote it meanwhile
    assert a.read_text() == "theirs" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_stale_temporaries_of_dead_runs_only(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = io_atomic._HOST
    stale = tmp_path / f".a.gpkg.mlsbrn-{host}{dead.pid}-abc123.part.gpkg"
    journal = tmp_path / f".a.gpkg.mlsbrn-{host}{dead.pid}-abc123.part.gpkg-journal"
    alive = tmp_path / f".a.gpkg.mlsbrn-{host}{os.getpid()}-abc123.part.gpkg"
    other_host = (
        tmp_path / f".a.gpkg.mlsbrn-{'0000' if host != '0000' else '0001'}{dead.pid}-abc123.part.gpkg"
    )
    user = tmp_path / ".a.gpkg.part.gpkg"
    for p in (stale, journal, alive, other_host, user):
        p.write_text("x")
    removed = clean_stale_temporaries(tmp_path)
    assert sorted(removed) == sorted([stale, journal])
    assert alive.exists() and other_host.exists() and user.exists()


def test_temporary_names_stay_legal_for_long_names(tmp_path):
    target = tmp_path / ("n" * 245 + ".gpkg")
    with atomic_path(target) as tmp:
        assert len(tmp.name) + len("-journal") <= 255 and tmp.parent == target.parent
        tmp.write_text("x")
    assert target.read_text() == "x"
    with pytest.raises(OutputError, match="bytes long"):
        check_outputs([tmp_path / ("n" * 300)])


def test_same_file_checks(tmp_path):
    img = tmp_path / "img.tif"
    img.write_text("image")
    (tmp_path / "sub").mkdir()
    os.link(img, tmp_path / "hard.gpkg")
    (tmp_path / "soft.gpkg").symlink_to(img)
    for out in (img, tmp_path / "sub" / ".." / "img.tif", tmp_path / "hard.gpkg", tmp_path / "soft.gpkg"):
        with pytest.raises(OutputError, match="is the input"):
            check_outputs([out], overwrite=True, inputs=[img])
    with pytest.raises(OutputError, match="same file"):
        check_outputs([tmp_path / "b.gpkg", tmp_path / "sub" / ".." / "b.gpkg"])
    if os.path.exists("/dev/null"):
        with pytest.raises(OutputError, match="not a regular file"):
            check_outputs(["/dev/null"], overwrite=True)
    assert img.read_text() == "image"


def test_old_file_moved_aside_by_a_killed_commit_is_put_back(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    tag = f"mlsbrn-{io_atomic._HOST}{dead.pid}-abc123"
    aside = tmp_path / f".b.gpkg.{tag}.old.gpkg"  # b.gpkg itself is missing: the kill came between renames
    aside.write_text("the user's old b.gpkg")
    kept = tmp_path / f".c.gpkg.{tag}.old.gpkg"  # c.gpkg is in place: the old copy is not needed
    kept.write_text("old c")
    (tmp_path / "c.gpkg").write_text("new c")
    cut = tmp_path / f".{'n' * 200}~.{tag}.old.gpkg"  # a cut name: its target is unknown
    cut.write_text("old n")
    assert clean_stale_temporaries(tmp_path) == [kept]
    assert (tmp_path / "b.gpkg").read_text() == "the user's old b.gpkg" and not aside.exists()
    assert (tmp_path / "c.gpkg").read_text() == "new c" and cut.exists()
