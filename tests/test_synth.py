"""The synthetic world: face model, performances, recipes, determinism, honesty of the problem."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.errors import InputError
from liplab.synth import face as fm
from liplab.synth import performance as pf
from liplab.synth import tracker_model as tm
from liplab.synth.recipe import load_recipe, parse_recipe

RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "default.toml"


def _normals(P, F):
    return np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])


def test_hq_topology_dense_mouth_and_front_facing():
    topo = fm.hq_topology("default")
    assert topo.mouth_vertices().sum() >= 10_000
    P = fm.evaluate(fm.GENERIC, np.zeros((1, fm.N_CONTROLS)), topo)[0]
    assert np.isfinite(P).all()
    n = _normals(P, topo.faces)
    area = np.linalg.norm(n, axis=1) / 2
    assert area.min() > 1e-7
    skin = topo.s[topo.faces].mean(1) > fm.S_BORDER
    assert (n[skin, 2] > 0).mean() > 0.97          # the skin faces the camera (+z)


def test_tracker_topology_differs_and_has_75_blendshapes():
    M = tm.build_tracker_model()
    hq = fm.hq_topology("default")
    assert M.neutral.shape[0] != hq.n_vertices
    assert M.blendshapes.shape == (75, M.neutral.shape[0], 3)
    assert len(set(M.blendshape_names)) == 75 and not any(n.startswith("sticky") for n in M.blendshape_names)
    # model space is not world space: other scale and origin
    face = fm.evaluate(fm.GENERIC, np.zeros((1, fm.N_CONTROLS)), fm.tracker_topology())[0]
    assert np.allclose(tm.model_to_face(M.neutral), face, atol=1e-9)
    assert np.ptp(M.neutral[:, 0]) > 5 * np.ptp(face[:, 0])
    # landmarks lie on the mesh near their parametric positions
    lm = M.landmarks(M.neutral)
    ref = tm.face_to_model(fm.evaluate_points(fm.GENERIC, np.zeros((1, fm.N_CONTROLS)), fm.landmark_params())[0])
    assert np.median(np.linalg.norm(lm - ref, axis=1)) < 2.0     # mm


def test_rolling_in_turns_and_reshapes_the_lip():
    """Rolling the upper lip in turns its profile into the mouth (the inner edge goes -z) *and* changes
    its shape: the red lip disappears inward (the border comes down toward the lip line) and the lip
    gets shorter along its profile — a rotation of an unchanged profile would keep that length."""
    topo = fm.hq_topology("quick")
    P0 = fm.evaluate(fm.GENERIC, np.zeros((1, fm.N_CONTROLS)), topo)[0]
    P1 = fm.evaluate(fm.GENERIC, fm.controls(roll_in_upper=1.0)[None], topo)[0]
    centre = np.isclose(topo.u, 0.25, atol=0.003)
    s = topo.s
    edge = centre & np.isclose(s, fm.S_INNER, atol=0.02)
    border = centre & np.isclose(s, fm.S_BORDER, atol=0.02)
    assert (P1 - P0)[edge].mean(0)[2] < -0.2                 # the lip edge goes into the mouth
    assert (P1 - P0)[border].mean(0)[1] < -0.1               # the vermilion border comes down

    def profile_length(P):
        idx = np.flatnonzero(centre & (s >= fm.S_INNER) & (s <= fm.S_BORDER))
        idx = idx[np.argsort(s[idx])]
        return np.linalg.norm(np.diff(P[idx], axis=0), axis=1).sum()

    assert profile_length(P1) < 0.9 * profile_length(P0)


def test_sticky_lips_join_in_the_middle_while_open():
    topo = fm.tracker_topology()
    c = fm.controls(jaw_open=0.5, sticky=1.0)[None]
    c0 = fm.controls(jaw_open=0.5)[None]
    P, P0 = fm.evaluate(fm.GENERIC, c, topo)[0], fm.evaluate(fm.GENERIC, c0, topo)[0]
    inner = np.isclose(topo.s, fm.S_INNER)
    up_mid = inner & np.isclose(topo.u, 0.25, atol=0.01)
    lo_mid = inner & np.isclose(topo.u, 0.75, atol=0.01)
    gap = lambda X: np.linalg.norm(X[up_mid].mean(0) - X[lo_mid].mean(0))  # noqa: E731
    assert gap(P0) > 1.0 and gap(P) < 0.3 * gap(P0)


def test_controls_and_identity_validation():
    with pytest.raises(InputError, match="unknown expression control"):
        fm.controls(smile=1.0)
    with pytest.raises(InputError, match="outside"):
        fm.controls(jaw_open=1.5)
    with pytest.raises(InputError, match="outside"):
        fm.Identity.from_dict({"upper_height": 5.0})
    with pytest.raises(InputError, match="unknown identity keys"):
        fm.Identity.from_dict({"lip_colour": 1})


def test_performance_deterministic_and_categorized():
    a = pf.performance(["rolling", "speech"], 80, np.random.default_rng(3))
    b = pf.performance(["rolling", "speech"], 80, np.random.default_rng(3))
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert a[0].shape == (80, fm.N_CONTROLS) and a[0].min() >= 0 and a[0].max() <= 1
    assert "rolling" in a[1] and "speech" in a[1]
    assert a[1][0] == "neutral"                     # takes start at the neutral pose
    with pytest.raises(InputError):
        pf.performance(["dance"], 20, np.random.default_rng(0))


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_a_scripted_rolling_take_rolls_each_lip_in_and_out(seed):
    """A training session is directed: its first two rolling key poses already cover all four roll
    kinds (a random draw left subjects of the default world without one, and their person-specific
    models extrapolated on it)."""
    rng = np.random.default_rng(seed)
    script = pf.roll_script(rng)
    assert sorted(script) == sorted([("in", "in"), ("out", "out"), ("in", "out"), ("out", "in")])
    (u0, l0), (u1, l1) = script[:2]
    assert u0 != u1 and l0 != l1
    poses = [pf.sample_pose("rolling", rng, roll=r) for r in script[:2]]
    for kind in pf.ROLL_KINDS:
        assert max(p[pf.I[kind]] for p in poses) >= 0.4
    # never in and out of the same lip in one pose
    for p in poses:
        for lip in ("upper", "lower"):
            assert min(p[pf.I[f"roll_in_{lip}"]], p[pf.I[f"roll_out_{lip}"]]) == 0.0


def test_scripting_changes_only_the_rolling_family():
    for fam in ("pucker", "sticky", "speech", "mixed"):
        a = pf.performance([fam], 40, np.random.default_rng(5))
        b = pf.performance([fam], 40, np.random.default_rng(5), scripted=True)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    C, _ = pf.performance(["rolling"], 40, np.random.default_rng(5), scripted=True)
    assert all(C[:, pf.I[k]].max() >= 0.4 for k in pf.ROLL_KINDS)


def test_recipe_validation(tmp_path):
    rec = load_recipe(RECIPE, "quick")
    assert set(rec.subjects) == {f"S{i}" for i in range(1, 7)}
    assert not rec.subjects["S5"].train and rec.subjects["S4"].outdoor and rec.subjects["S6"].outdoor
    assert not any(t.subject == "S5" and t.kind == "train" for t in rec.takes)
    with pytest.raises(InputError, match="profile 'huge' does not exist"):
        load_recipe(RECIPE, "huge")
    import tomllib
    raw = tomllib.loads(RECIPE.read_text())
    raw["subjects"]["S1"]["lip_colour"] = 1
    with pytest.raises(InputError, match="unknown identity keys"):
        parse_recipe(raw, "quick")
    raw = tomllib.loads(RECIPE.read_text())
    raw["colour"] = 1
    with pytest.raises(InputError, match="unknown key"):
        parse_recipe(raw, "quick")


def test_problem_is_honest_floor_ordering():
    """The tracker's representational floor is >= 0.1 cm on hard frames and clearly lower on easy ones
    (subsampled here; `liplab evaluate honesty` reports it on the whole dataset)."""
    from liplab.synth.honesty import representational_floor

    rec = load_recipe(RECIPE, "quick")
    model = tm.build_tracker_model()
    rng = np.random.default_rng(5)
    hard, easy = [], []
    for name in ("S1", "S3"):
        ident = rec.subjects[name].identity
        for fam, bucket in (("rolling", hard), ("sticky", hard), ("pucker", hard), ("speech", easy),
                            ("neutral", easy)):
            C, cats = pf.performance([fam], 40, rng)
            keep = [i for i, c in enumerate(cats) if (c in pf.HARD_CATEGORIES) == (bucket is hard)
                    and c != "other"][::4][:6]
            bucket.extend(representational_floor(ident, C[keep], model))
    assert np.mean(hard) >= 0.1
    assert np.mean(easy) < 0.5 * np.mean(hard)


def test_floor_one_pass_equals_the_two_reference_passes():
    """floor_frames (one HQ surface and scene per frame, mouth-only closest points) gives bit for bit what
    the two passes of the reference give (without and with the ICP refit)."""
    from liplab.synth.honesty import _floor_reference, floor_frames, representational_floor

    rec = load_recipe(RECIPE, "quick")
    model = tm.build_tracker_model()
    C, cats = pf.performance(["rolling", "speech"], 24, np.random.default_rng(3))
    C = C[::8][:3]
    ident = rec.subjects["S3"].identity
    got = floor_frames(ident, C, model, icp_iterations=2)
    ref = _floor_reference(ident, C, model, icp_iterations=2)
    for a, b in zip(got, ref):
        assert np.array_equal(a, b), (a, b)
    e, s = representational_floor(ident, C, model, surface=True, icp_iterations=2)
    assert np.array_equal(e, ref[0]) and np.array_equal(s, ref[2])


class _ReversedExecutor:
    """Runs the tasks last to first (as a cluster may finish them), results in task order."""

    distributed = True

    def run(self, tasks, *, desc):
        out = [None] * len(tasks)
        for i in reversed(range(len(tasks))):
            out[i] = tasks[i].fn(*tasks[i].args)
        return out


def test_floor_table_is_the_same_for_any_task_order():
    from liplab.synth.honesty import floor_table

    rec = load_recipe(RECIPE, "quick")
    C, cats = pf.performance(["rolling", "neutral"], 16, np.random.default_rng(4))
    subjects = {"S1": rec.subjects["S1"].identity}
    args = ({"S1": C}, {"S1": list(cats)})
    a = floor_table(subjects, *args, max_frames_per_category=1, seed=1)
    b = floor_table(subjects, *args, max_frames_per_category=1, seed=1, executor=_ReversedExecutor())
    assert a.equals(b) and list(a.columns) == ["subject", "category", "frames", "floor_cm", "surface_floor_cm",
                                               "surface_floor_icp_cm"]
    assert (a["frames"] == 1).all() and len(a) == len(set(cats))


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "generation_log.json"}


def test_generation_is_deterministic_and_refuses_overwrite(tmp_path, cli):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        code, out_txt, err = cli("synth", RECIPE, "--out", out, "--profile", "quick", "--subjects", "S5")
        assert code == 0, err
    da, db = _digest(a), _digest(b)
    assert da == db and any(k.endswith(".usdc") for k in da) and any(k.endswith(".png") for k in da)
    code, _, err = cli("synth", RECIPE, "--out", a, "--profile", "quick", "--subjects", "S5")
    assert code == 2 and "already holds a dataset" in err
    assert _digest(a) == da                         # untouched
    code, _, err = cli("synth", RECIPE, "--out", tmp_path / "c", "--profile", "nope")
    assert code == 2 and "does not exist" in err and not (tmp_path / "c").exists()
