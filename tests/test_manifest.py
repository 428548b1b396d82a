"""The dataset manifest (liplab.dataset.manifest): roles, not names."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.dataset import manifest as mf
from liplab.dataset.manifest import Manifest, SubjectEntry, TakeEntry
from liplab.errors import InputError


def _dataset(root, takes: dict[str, list[str]], attrs: dict | None = None) -> Dataset:
    """A dataset with empty 2-frame takes; ``attrs`` = {(subject, take): {name: value}} take attributes."""
    ds = Dataset.create(root)
    for s, names in takes.items():
        subj = ds.add_subject(s)
        for n in names:
            t = subj.create_take(n, fps=30)
            t.write_frame_data("Capture", "x", np.zeros((2, 1), np.float32))
            for k, v in (attrs or {}).get((s, n), {}).items():
                t.write_attribute("", k, v)
            t.save()
    return ds


def test_derived_manifest_of_an_old_dataset(tmp_path):
    """No manifest stored: roles from liplab:kind, else the names, else train; subjects with a train take
    are trainable; conditions from liplab:lighting."""
    ds = _dataset(tmp_path / "ds", {"S1": ["reference", "train_01_roll", "test_01", "calib_sun", "take7"],
                                    "S5": ["reference", "test_01", "outdoor_01"]},
                  attrs={("S1", "take7"): {"kind": "test", "lighting": "studio_warm"},
                         ("S5", "outdoor_01"): {"lighting": "outdoor_sun"}})
    m = ds.manifest()
    assert mf.read_stored(ds) is None
    assert m.role("S1", "reference") == "reference" and m.role("S1", "train_01_roll") == "train"
    assert m.role("S1", "calib_sun") == "calibration" and m.role("S5", "outdoor_01") == "outdoor"
    assert m.role("S1", "take7") == "test" and m.condition("S1", "take7") == "studio_warm"  # kind beats the name
    assert m.takes_with("test") == [("S1", "take7"), ("S1", "test_01"), ("S5", "test_01")]
    assert m.takes_with("test", subjects=["S5"]) == [("S5", "test_01")]
    assert m.trainable_subjects() == ["S1"] and m.held_out_subjects() == ["S5"]
    assert m.conditions() == ["outdoor_sun", "studio_warm"]
    with pytest.raises(InputError, match="no take S1/nothing"):
        m.role("S1", "nothing")
    with pytest.raises(InputError, match="unknown take role 'unseen'"):
        m.takes_with("unseen")
    # an imported take with a name no rule knows is a training take (as the contour stage treats it)
    ds2 = _dataset(tmp_path / "ds2", {"A": ["take1"]})
    assert ds2.manifest().role("A", "take1") == "train" and ds2.manifest().trainable_subjects() == ["A"]


def test_set_manifest_round_trips_through_dataset_usda(tmp_path):
    ds = _dataset(tmp_path / "ds", {"A": ["ref", "t-1.v2", "t2"], "B": ["phone"]})
    m = Manifest({"A": SubjectEntry(True), "B": SubjectEntry(False)},
                 {("A", "ref"): TakeEntry("reference", "studio"), ("A", "t-1.v2"): TakeEntry("train", "studio"),
                  ("A", "t2"): TakeEntry("test"), ("B", "phone"): TakeEntry("outdoor", "outdoor_sun")})
    ds.set_manifest(m)
    text = (ds.root / "dataset.usda").read_text()
    assert 'def Scope "Manifest"' in text and "liplab:takeRole" in text  # readable, liplab: namespace
    back = Dataset.open(ds.root).manifest()
    assert back.subjects == m.subjects and back.takes == m.takes
    assert back.role("A", "t-1.v2") == "train" and back.condition("A", "t2") is None
    # a take deleted later is dropped (the manifest describes the takes on disk) and validate warns
    (ds.root / "A" / "t2.usdc").unlink()
    assert ("A", "t2") not in Dataset.open(ds.root).manifest().takes
    from liplab.dataset.validate import validate_path

    report = validate_path(ds.root, usd_validators=False)
    assert any("names take A/t2, which does not exist" in str(w) for w in report.warnings)


@pytest.mark.parametrize("bad, message", [
    (Manifest({"Z": SubjectEntry(True)}), "names subject 'Z', which dataset"),
    (Manifest({}, {("A", "nope"): TakeEntry("train")}), "names take A/nope, which does not exist"),
    (Manifest({}, {("A", "t1"): TakeEntry("unseen")}), "unknown take role 'unseen'"),
    (Manifest({}, {("A", "t1"): TakeEntry("train", "sun light")}), "is not a valid lighting name"),
    (Manifest({}, {("A", "t1"): TakeEntry("reference"), ("A", "t2"): TakeEntry("reference")}), "two reference takes"),
])
def test_set_manifest_refuses_and_writes_nothing(tmp_path, bad, message):
    ds = _dataset(tmp_path / "ds", {"A": ["t1", "t2"]})
    before = (ds.root / "dataset.usda").read_bytes()
    with pytest.raises(InputError, match=message):
        ds.set_manifest(bad)
    assert (ds.root / "dataset.usda").read_bytes() == before


def test_toml_round_trip_and_example():
    m = mf.parse_toml(mf.TOML_EXAMPLE)
    assert m.subjects == {"A": SubjectEntry(True), "B": SubjectEntry(False)}
    assert m.takes[("A", "take2")] == TakeEntry("test") and m.takes[("B", "phone1")] == TakeEntry("outdoor", "outdoor_sun")
    m.takes[("A", "odd.name-1")] = TakeEntry("calibration", "outdoor_sun")
    back = mf.parse_toml(mf.to_toml(m, header="a header"))
    assert back.subjects == m.subjects and back.takes == m.takes
    for text, message in [("[subjects.A]\ntrain = 1\n", "must be true or false"),
                          ("[subjects.A]\ntakes.t = 'trainn'\n", "unknown take role 'trainn'"),
                          ("[subjects.A]\ntakes.t = { role = 'train', lighting = 'x' }\n", "unknown key(s) lighting"),
                          ("[subject.A]\n", "unknown top-level key(s) subject"),
                          ("[subjects.A\n", "is not valid TOML")]:
        with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
            mf.parse_toml(text)


def test_convert_manifest_cli(cli, tmp_path):
    ds = _dataset(tmp_path / "ds", {"A": ["reference", "take1", "take2"], "B": ["phone"]})
    code, out, err = cli("convert", "manifest", "--dataset", ds.root)
    assert code == 0 and "derived: no manifest stored yet" in out
    printed = mf.parse_toml(out)
    assert printed.takes == ds.manifest().takes            # the printed manifest is the current one
    (tmp_path / "m.toml").write_text('[subjects.A]\ntrain = true\n[subjects.A.takes]\ntake2 = "test"\n'
                                     '[subjects.B]\ntrain = false\ntakes.phone = { role = "outdoor", condition = "sun" }\n')
    code, out, err = cli("convert", "manifest", tmp_path / "m.toml", "--dataset", ds.root)
    assert code == 0, err
    m = Dataset.open(ds.root).manifest()
    assert m.role("A", "take2") == "test" and m.role("A", "take1") == "train" and m.role("B", "phone") == "outdoor"
    assert m.trainable_subjects() == ["A"] and m.condition("B", "phone") == "sun"
    assert "2 take(s) and 1 subject(s) changed" in err  # B: trainable (derived) -> held out
    # merged: a second file changes one take and keeps the rest; --replace forgets the rest
    (tmp_path / "m2.toml").write_text('[subjects.A.takes]\ntake1 = "calibration"\n')
    assert cli("convert", "manifest", tmp_path / "m2.toml", "--dataset", ds.root)[0] == 0
    m = Dataset.open(ds.root).manifest()
    assert m.role("A", "take1") == "calibration" and m.role("A", "take2") == "test" and not m.subjects["B"].train
    assert cli("convert", "manifest", tmp_path / "m2.toml", "--dataset", ds.root, "--replace")[0] == 0
    m = Dataset.open(ds.root).manifest()
    assert m.role("A", "take2") == "train" and m.role("B", "phone") == "train"   # derived again
    # bad manifests: one line, exit 2, dataset.usda untouched
    before = (ds.root / "dataset.usda").read_bytes()
    (tmp_path / "bad.toml").write_text('[subjects.A.takes]\ntake9 = "test"\n')
    code, _, err = cli("convert", "manifest", tmp_path / "bad.toml", "--dataset", ds.root)
    assert code == 2 and "names take A/take9, which does not exist" in err and err.count("\n") == 1
    assert (ds.root / "dataset.usda").read_bytes() == before


def test_role_flags_on_take_converters(cli, tmp_path):
    from bad_inputs.inputs import camera_entry, grid_faces, grid_points, write_images
    import json

    ds = tmp_path / "ds"
    np.savez(tmp_path / "gt.npz", points=grid_points(), faces=grid_faces())
    write_images(tmp_path / "frames")
    (tmp_path / "cams.json").write_text(json.dumps({"cameras": {"mono": camera_entry()}}))
    common = ["--dataset", ds, "--subject", "A"]
    code, _, err = cli("convert", "images", tmp_path / "frames", "--camera", "mono", *common, "--take", "first",
                       "--role", "test", "--condition", "studio")
    assert code == 0 and "manifest: take A/first has role test, condition studio" in err
    # a test take first does not freeze the subject as held out: a train take later makes it trainable
    assert Dataset.open(ds).manifest().trainable_subjects() == []
    assert cli("convert", "npz", tmp_path / "gt.npz", *common, "--take", "second", "--role", "train")[0] == 0
    m = Dataset.open(ds).manifest()
    assert m.trainable_subjects() == ["A"] and m.role("A", "first") == "test" and m.condition("A", "first") == "studio"
    # --condition alone keeps the role; --add keeps both unless given
    assert cli("convert", "cameras", tmp_path / "cams.json", *common, "--take", "first", "--add",
               "--condition", "studio_warm")[0] == 0
    m = Dataset.open(ds).manifest()
    assert m.takes[("A", "first")] == TakeEntry("test", "studio_warm")
    # a bad condition is refused before anything is written
    before = sorted(p.name for p in (ds / "A").iterdir())
    code, _, err = cli("convert", "npz", tmp_path / "gt.npz", *common, "--take", "third", "--condition", "bad light")
    assert code == 2 and "not a valid lighting name" in err and sorted(p.name for p in (ds / "A").iterdir()) == before
    code, out, _ = cli("info", ds)
    assert "take first [test, studio_warm]" in out and "subject A (trainable)" in out


def test_synth_writes_the_manifest(quick_dataset):
    ds = Dataset.open(quick_dataset)
    stored = mf.read_stored(ds)
    assert stored is not None
    m = ds.manifest()
    assert m.trainable_subjects() == ["S1", "S4"] and m.held_out_subjects() == ["S5"]
    assert m.role("S1", "reference") == "reference" and m.role("S4", "outdoor_01") == "outdoor"
    assert m.takes_with("calibration") == [k for k in m.takes if k[1].startswith("calib_")]
    # the stored manifest agrees with what the world wrote on the takes (kind, lighting)
    for (s, t), e in m.takes.items():
        take = ds.subject(s).take(t)
        assert e.role == take.read_attribute("", "kind") and e.condition == take.read_attribute("", "lighting")
    assert m.takes_with("calibration", subjects=["S4"]) and not m.takes_with("train", subjects=["S5"])


def test_info_path_forms_agree(cli, quick_dataset):
    """info, validate and export take DATASET/SUBJECT/TAKE with or without .usdc."""
    take = quick_dataset / "S1" / "test_01"
    a = cli("info", take, "--json")
    b = cli("info", f"{take}.usdc", "--json")
    assert a[0] == b[0] == 0 and a[1] == b[1]
    assert '"role": "test"' in a[1]
    code, out, _ = cli("info", quick_dataset / "S1")
    assert code == 0 and "subject S1 (trainable)" in out
    code, out, _ = cli("info", quick_dataset)
    assert code == 0 and "pipeline (what each stage needs" in out and "manifest (stored in dataset.usda)" in out
    for form in (take, f"{take}.usdc"):
        code, out, _ = cli("validate", form, "--quick", "--no-usd-validators")
        assert code == 0 and "validated 1 layer(s)" in out, out
    code, _, err = cli("export", quick_dataset / "S1", "--out", "/nonexistent/x.usdc")
    assert code == 2 and "export writes one take (DATASET/SUBJECT/TAKE" in err


def test_concurrent_role_updates_lose_nothing(tmp_path):
    """Two writers setting the roles of different takes at once (as two `convert --role` processes would)."""
    import threading

    names = [f"t{i:02d}" for i in range(16)]
    ds = _dataset(tmp_path / "ds", {"A": names})
    errors = []

    def worker(part):
        try:
            d = Dataset.open(ds.root)
            for n in part:
                mf.update_take(d, "A", n, role="test", condition=f"c_{n}")
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(names[k::2],)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    stored = mf.read_stored(Dataset.open(ds.root))
    assert {t for _, t in stored.takes} == set(names)
    assert all(e == TakeEntry("test", f"c_{t}") for (_, t), e in stored.takes.items())
