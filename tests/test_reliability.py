"""The reliability mechanisms of issue #14, one by one: the writer lock, the stale-write check of
Take.save, multi-file outputs installed as one unit (a crash at every step), debris found and fixed
without disturbing live writers, and synth cleaning up after itself."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.errors import InputError
from liplab.io_utils import LockBusy, UnitWriter, is_locked, path_lock, recover_units


def _strip(T):
    return np.array([[i, i + 1, i + 2] for i in range(T)])


def _take(tmp_path, name="T1"):
    ds = Dataset.create(tmp_path / "ds")
    take = ds.add_subject("S1").create_take(name, fps=30)
    take.write_mesh("GroundTruth", np.random.default_rng(0).standard_normal((3, 8, 3)).astype(np.float32), _strip(6))
    take.save()
    return ds, take


# ---------------------------------------------------------------------- locks
def test_save_refuses_a_take_rewritten_since_it_was_read(tmp_path):
    ds, _ = _take(tmp_path)
    a = ds.subject("S1").take("T1")
    b = ds.subject("S1").take("T1")
    a.write_attribute("", "note", "a")
    a.save()
    b.write_attribute("", "note", "b")
    before = a.path.read_bytes()
    with pytest.raises(InputError, match="was rewritten by another process while this command ran"):
        b.save()
    assert a.path.read_bytes() == before  # a's update is not lost
    a.write_attribute("", "note", "a2")
    a.save()  # the writer that saved knows the file it wrote: it may save again
    assert ds.subject("S1").take("T1").read_attribute("", "note") == "a2"


def test_creating_one_take_twice_refuses_the_second(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    subj = ds.add_subject("S1")
    a = subj.create_take("T1", fps=30, overwrite=True)
    b = subj.create_take("T1", fps=30, overwrite=True)
    for t in (a, b):
        t.write_mesh("GroundTruth", np.zeros((2, 4, 3), np.float32) + np.arange(4.0)[:, None] ** [1, 2, 0], _strip(2))
    a.save()
    with pytest.raises(InputError, match="was created by another process"):
        b.save()


def test_lock_follows_an_atomically_replaced_file(tmp_path):
    """A writer queued on a take that the holder replaces gets the lock of the new file, not of the old
    inode (else a third writer could lock the new file at the same time)."""
    path = tmp_path / "t.usdc"
    path.write_bytes(b"v1")
    seen = {}
    holder_in = threading.Event()

    def holder():
        with path_lock(path):
            holder_in.set()
            time.sleep(0.3)
            tmp = tmp_path / ".t.x.tmp.usdc"
            tmp.write_bytes(b"v2")
            os.replace(tmp, path)

    def waiter():
        holder_in.wait()
        with path_lock(path):
            seen["read"] = path.read_bytes()
            probe = threading.Thread(target=lambda: seen.setdefault("new file locked", is_locked(path)))
            probe.start()
            probe.join()
            seen["re-entrant"] = not is_locked(path)  # this thread holds it: taking it again does not wait

    threads = [threading.Thread(target=holder), threading.Thread(target=waiter)]
    for t in threads:
        t.start()
    holder_in.wait()
    time.sleep(0.05)
    assert is_locked(path)
    for t in threads:
        t.join()
    assert seen == {"read": b"v2", "new file locked": True, "re-entrant": True}


def test_non_blocking_lock_reports_busy(tmp_path):
    held, release = threading.Event(), threading.Event()

    def hold():
        with path_lock(tmp_path):
            held.set()
            release.wait(5)
    t = threading.Thread(target=hold)
    t.start()
    held.wait()
    try:
        with pytest.raises(LockBusy, match="being written by another liplab process"):
            with path_lock(tmp_path, blocking=False):
                pass
    finally:
        release.set()
        t.join()
    with path_lock(tmp_path, blocking=False) as locked:
        assert locked
    with path_lock(tmp_path / "missing") as locked:
        assert locked is False


# ---------------------------------------------------------------------- multi-file outputs
def _unit_write(folder: Path, version: str, crash_at: int | None) -> None:
    """Write main.txt + its sidecar folder side/ (3 files) of ``version`` with UnitWriter; with
    ``crash_at``, the process dies (os._exit, no clean-up at all) at that os.replace / rmtree call."""
    import liplab.io_utils as io

    calls = [0]
    real_replace, real_rmtree = os.replace, io.shutil.rmtree

    def step(fn):
        def wrapped(*a, **k):
            if crash_at is not None and calls[0] == crash_at:
                os._exit(9)
            calls[0] += 1
            return fn(*a, **k)
        return wrapped

    io.os.replace = step(real_replace)
    io.shutil.rmtree = step(real_rmtree)
    try:
        with UnitWriter(folder / "main.txt", "export", overwrite=True) as unit:
            staged, name = unit.sidecar("main_side")
            staged.mkdir()
            for i in range(3):
                (staged / f"{i}.txt").write_text(f"{version} {i}")
            unit.commit(lambda tmp: tmp.write_text(f"{version} -> {name}"),
                        remove=[p.name for p in folder.iterdir() if p.name.startswith("main_side")])
    finally:
        io.os.replace, io.shutil.rmtree = real_replace, real_rmtree


def _consistent(folder: Path) -> str:
    """The version in place: main.txt and every file of the folder it references agree and are complete."""
    version, name = (folder / "main.txt").read_text().split(" -> ")
    side = folder / name
    assert sorted(p.name for p in side.iterdir()) == ["0.txt", "1.txt", "2.txt"]
    assert all((side / f"{i}.txt").read_text() == f"{version} {i}" for i in range(3))
    return version


@pytest.mark.parametrize("crash_at", range(6))
def test_unit_install_survives_a_crash_at_every_step(tmp_path, crash_at):
    _unit_write(tmp_path, "old", None)
    assert _consistent(tmp_path) == "old"
    pid = os.fork()
    if pid == 0:  # the writer that dies
        try:
            _unit_write(tmp_path, "new", crash_at)
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    crashed = os.WIFEXITED(status) and os.WEXITSTATUS(status) == 9
    state = _consistent(tmp_path)  # right after the kill: a complete set, old or new
    assert state in ("old", "new")
    assert recover_units(tmp_path, "main", "export") == []
    assert _consistent(tmp_path) == state
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 2 and "main.txt" in names, names  # the main file and its one sidecar, no debris
    if not crashed:
        assert state == "new"


def test_unit_install_rolls_back_on_error(tmp_path):
    _unit_write(tmp_path, "old", None)
    snapshot = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(RuntimeError):
        with UnitWriter(tmp_path / "main.txt", "export", overwrite=True) as unit:
            staged, name = unit.sidecar("main_side")
            staged.mkdir()
            (staged / "0.txt").write_text("new")

            def fail(tmp):
                raise RuntimeError("validation failed")
            unit.commit(fail, remove=["main_side"])
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == snapshot


def test_a_live_export_is_never_recovered(tmp_path):
    with UnitWriter(tmp_path / "main.txt", "export", overwrite=True) as unit:
        staged, _ = unit.sidecar("main_side")
        staged.mkdir()
        t = threading.Thread(target=lambda: setattr(t, "busy", recover_units(tmp_path, "main", "export")))
        t.start()
        t.join()
        assert t.busy == [unit.dir] and unit.dir.is_dir()  # left alone: its writer holds it
        with pytest.raises(InputError, match="another liplab process is writing"):
            def second():
                with UnitWriter(tmp_path / "main.txt", "export", overwrite=True):
                    pass
            err = []
            th = threading.Thread(target=lambda: _capture(second, err))
            th.start()
            th.join()
            raise err[0]
        unit.commit(lambda tmp: tmp.write_text("x -> main_side"))


def _capture(fn, errors):
    try:
        fn()
    except Exception as e:  # noqa: BLE001
        errors.append(e)


# ---------------------------------------------------------------------- debris
def test_validate_fix_removes_debris_but_not_what_a_writer_holds(tmp_path, cli):
    from liplab.dataset.images import write_image

    ds, take = _take(tmp_path)
    s1 = ds.root / "S1"
    orphan = s1 / "frames" / "mono" / "T1"
    orphan.mkdir(parents=True)
    write_image(orphan / "000000.png", np.zeros((4, 4, 3), np.uint8))
    stale_import = s1 / "frames" / "mono" / ".T1.import-abc"
    stale_import.mkdir()
    live_import = s1 / "frames" / "mono" / ".T1.import-live"
    live_import.mkdir()
    stale_tmp = s1 / ".T1.deadbeef.tmp.usdc"
    stale_tmp.write_bytes(b"half")
    code, out, _ = cli("validate", ds.root, "--strict", "--no-usd-validators")
    assert code == 1 and out.count("warning:") == 4, out
    held, release = threading.Event(), threading.Event()

    def writer():  # a live convert: holds its staging folder and the take
        with path_lock(live_import), path_lock(take.path):
            held.set()
            release.wait(10)
    th = threading.Thread(target=writer)
    th.start()
    held.wait()
    try:
        code, out, _ = cli("validate", ds.root, "--fix", "--no-usd-validators")
        # the orphan's owner take T1 is locked (a conversion may be switching to it) and so is its
        # take file's temporary: both wait; the stale staging folder goes, the live one stays
        assert not stale_import.exists() and live_import.exists() and orphan.exists() and stale_tmp.exists()
    finally:
        release.set()
        th.join()
    code, out, _ = cli("validate", ds.root, "--fix", "--no-usd-validators")
    assert out.count("fixed: removed") == 3, out
    code, out, _ = cli("validate", ds.root, "--strict", "--no-usd-validators")
    assert code == 0, out
    assert take.path.is_file() and Dataset.open(ds.root).subject("S1").take("T1").num_frames == 3


def test_convert_images_cleans_up_after_a_killed_import(tmp_path, cli):
    """Orphaned frame folders and staging folders of earlier, killed imports of a take are removed by
    the next import of that take."""
    from liplab.dataset.images import write_image

    src = tmp_path / "frames"
    src.mkdir()
    for i in range(3):
        write_image(src / f"{i}.png", np.full((6, 8, 3), i, np.uint8))
    ds, take = _take(tmp_path)
    cam = ds.root / "S1" / "frames" / "mono"
    for leftover in (cam / "T1", cam / "T1-2", cam / ".T1.import-dead"):
        leftover.mkdir(parents=True)
        (leftover / "x.png").write_bytes(b"junk")
    code, _, err = cli("convert", "images", src, "--camera", "mono", "--dataset", ds.root, "--subject", "S1",
                       "--take", "T1", "--add")
    assert code == 0, err
    t = Dataset.open(ds.root).subject("S1").take("T1")
    used = {p.parent.name for p in t.assets("mono", "frame")}
    assert sorted(p.name for p in cam.iterdir()) == sorted(used) and len(used) == 1


def test_export_overwrite_keeps_one_complete_set(tmp_path, cli):
    """Re-exports with a plate alternate the sidecar name (the old set stays complete until the new
    file replaces it) and leave exactly the file and the folder it references."""
    from liplab.camera import PinholeCamera
    from liplab.dataset.images import write_image

    ds, take = _take(tmp_path)
    take.write_camera(PinholeCamera.look_at([0, 0, 60], [0, 0, 0], fx=50, width=8, height=6, name="mono"))
    d = take.default_asset_dir("mono", "frame")
    d.mkdir(parents=True)
    take.write_assets("mono", "frame", [write_image(d / f"{i}.png", np.full((6, 8, 3), i, np.uint8)) for i in range(3)])
    take.save()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    seen = []
    for _ in range(3):
        code, _, err = cli("export", take.path, "--out", out_dir / "x.usda", "--plate", "--overwrite", "--what", "truth")
        assert code == 0, err
        names = sorted(p.name for p in out_dir.iterdir())
        assert len(names) == 2 and "x.usda" in names, names
        plate = next(n for n in names if n != "x.usda")
        assert f"./{plate}/000000.png" in (out_dir / "x.usda").read_text()
        seen.append(plate)
    assert seen == ["x_plate", "x_plate-2", "x_plate"]


# ---------------------------------------------------------------------- synth
def test_synth_cleans_up_builds_of_killed_runs(tmp_path):
    from liplab.synth.generate import _remove_stale_builds

    out = tmp_path / "ds"
    stale = tmp_path / ".ds.building-999999"
    live = tmp_path / f".ds.building-{os.getpid()}0"
    aside = tmp_path / ".ds.old-999999"
    for p in (stale, live, aside):
        p.mkdir()
        (p / "dataset.usda").write_text("x")
    held, release = threading.Event(), threading.Event()

    def build():
        with path_lock(live):
            held.set()
            release.wait(10)
    th = threading.Thread(target=build)
    th.start()
    held.wait()
    try:
        _remove_stale_builds(out)
    finally:
        release.set()
        th.join()
    # killed between the two renames of the final swap: the previous dataset comes back under its name
    assert out.is_dir() and (out / "dataset.usda").read_text() == "x" and not aside.exists()
    assert not stale.exists() and live.exists()


def test_synth_sigterm_leaves_no_build_folder(tmp_path):
    def default_signals():
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    recipe = Path(__file__).resolve().parents[1] / "datasets" / "default.toml"
    p = subprocess.Popen([sys.executable, "-m", "liplab", "synth", str(recipe), "--out", str(tmp_path / "q"),
                          "--profile", "quick", "--subjects", "S1"], env=dict(os.environ, LIPLAB_PROGRESS="0"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    t0 = time.monotonic()
    while not list(tmp_path.glob(".q.building-*")) and p.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
