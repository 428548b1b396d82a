"""Performances of the synthetic world: expression control curves, frame categories, head motion.

A take is a sequence of key poses with eased transitions in and out (starting and ending at the
neutral), holds, and a little low-pass jitter. Each *family* samples key poses that exercise one
phenomenon the paper is about (rolling, pucker/kiss, sticky lips, compression, smiles, speech);
``mixed`` draws from all of them. Every frame gets a category from its control values (used to
break the evaluation down, never by the pipeline).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from liplab.errors import InputError
from liplab.synth import face as fm

FAMILIES = ("neutral", "rolling", "pucker", "sticky", "press", "smile", "speech", "mixed")
CATEGORIES = ("sticky", "rolling", "pucker", "press", "smile", "speech", "neutral", "other")
HARD_CATEGORIES = ("rolling", "pucker", "sticky")
EASY_CATEGORIES = ("neutral", "speech")

I = fm.CONTROL_INDEX

# Visemes as control settings (a speech-animation convention: one mouth shape per phoneme class).
VISEMES = {
    "sil": {},
    "PP": {"press": 0.45},
    "FF": {"roll_in_lower": 0.35, "upper_raise_L": 0.15, "upper_raise_R": 0.15, "jaw_open": 0.06},
    "TH": {"jaw_open": 0.14},
    "DD": {"jaw_open": 0.18, "stretch_L": 0.1, "stretch_R": 0.1},
    "kk": {"jaw_open": 0.22},
    "CH": {"funnel": 0.35, "jaw_open": 0.12},
    "SS": {"stretch_L": 0.25, "stretch_R": 0.25, "jaw_open": 0.05},
    "nn": {"jaw_open": 0.12},
    "RR": {"funnel": 0.2, "pucker": 0.15, "jaw_open": 0.1},
    "aa": {"jaw_open": 0.45},
    "E": {"jaw_open": 0.28, "stretch_L": 0.2, "stretch_R": 0.2},
    "I": {"stretch_L": 0.35, "stretch_R": 0.35, "smile_L": 0.12, "smile_R": 0.12, "jaw_open": 0.12},
    "O": {"pucker": 0.3, "funnel": 0.2, "jaw_open": 0.3},
    "U": {"pucker": 0.4, "jaw_open": 0.1},
}


def _pose(**kw) -> np.ndarray:
    c = np.zeros(fm.N_CONTROLS)
    for k, v in kw.items():
        c[I[k]] = np.clip(v, 0, 1)
    return c


ROLL_KINDS = ("roll_in_upper", "roll_in_lower", "roll_out_upper", "roll_out_lower")


def roll_script(rng: np.random.Generator) -> list[tuple[str, str]]:
    """The four (upper, lower) roll combinations in the order a capture director asks for them.

    The first two are complementary ((in, in) then (out, out), or (in, out) then (out, in), in a random
    order), so the first two key poses of a scripted rolling take already roll each lip in and out; the
    other two follow in a random order.
    """
    pairs = [[("in", "in"), ("out", "out")], [("in", "out"), ("out", "in")]]
    first = int(rng.integers(2))
    a, b = pairs[first], pairs[1 - first]
    return [a[i] for i in rng.permutation(2)] + [b[i] for i in rng.permutation(2)]


def sample_pose(family: str, rng: np.random.Generator, *, roll: tuple[str, str] | None = None) -> np.ndarray:
    """One key pose (N_CONTROLS,) of a family.

    ``roll`` (rolling only): the (upper, lower) directions, "in" or "out", of a scripted pose that
    rolls both lips; without it the roll kinds are a random draw.
    """
    u = rng.uniform
    if family == "neutral":
        return _pose(jaw_open=u(0, 0.08), smile_L=u(0, 0.06), smile_R=u(0, 0.06))
    if family == "rolling":
        c = np.zeros(fm.N_CONTROLS)
        if roll is not None:
            upper, lower = (f"roll_{d}_{lip}" for d, lip in zip(roll, ("upper", "lower")))
            first, second = (upper, lower) if rng.random() < 0.5 else (lower, upper)
            c[I[first]] = u(0.55, 1.0)
            c[I[second]] = u(0.4, 1.0)
        else:
            first = rng.choice(ROLL_KINDS)
            c[I[first]] = u(0.55, 1.0)
            if rng.random() < 0.5:     # often both lips, never in and out of the same lip
                same_lip = first.split("_")[-1]
                c[I[rng.choice([k for k in ROLL_KINDS if not k.endswith(same_lip)])]] = u(0.4, 1.0)
        if rng.random() < 0.5:
            c[I["jaw_open"]] = u(0.0, 0.3)
        if rng.random() < 0.4:
            c[I["press"]] = u(0.0, 0.5)
        if rng.random() < 0.3:
            c[I[rng.choice(["smile_L", "smile_R"])]] = u(0.0, 0.35)
        return c
    if family == "pucker":
        c = _pose(pucker=u(0.5, 1.0)) if rng.random() < 0.65 else _pose(funnel=u(0.5, 1.0), pucker=u(0, 0.4))
        if rng.random() < 0.5:
            c[I[rng.choice(["protrude_upper", "protrude_lower"])]] = u(0.2, 0.7)
        if rng.random() < 0.4:
            c[I["jaw_open"]] = u(0.0, 0.3)
        if rng.random() < 0.3:
            c[I[rng.choice(["mouth_left", "mouth_right"])]] = u(0.0, 0.4)
        return c
    if family == "sticky":
        return _pose(sticky=1.0, jaw_open=u(0.2, 0.7), press=u(0, 0.3) if rng.random() < 0.3 else 0.0)
    if family == "press":
        c = _pose(press=u(0.5, 1.0))
        if rng.random() < 0.35:
            c[I["puff"]] = u(0.3, 1.0)
        if rng.random() < 0.3:
            c[I[rng.choice(["roll_in_upper", "roll_in_lower"])]] = u(0.0, 0.3)
        return c
    if family == "smile":
        kind = rng.choice(["smile", "frown", "smirk", "stretch"])
        if kind == "smirk":
            c = _pose(**{f"smirk_{rng.choice(['L', 'R'])}": u(0.5, 1.0)})
        else:
            a = u(0.4, 1.0)
            c = _pose(**{f"{kind}_L": a * u(0.7, 1.0), f"{kind}_R": a * u(0.7, 1.0)})
        if rng.random() < 0.5:
            c[I["jaw_open"]] = u(0.0, 0.35)
        return c
    if family == "mixed":
        return sample_pose(rng.choice([f for f in FAMILIES if f not in ("mixed", "speech")]), rng)
    raise InputError(f"unknown performance family '{family}'; valid: {', '.join(FAMILIES)}")


def _ease(x):
    return x * x * (3 - 2 * x)


def keyframe_curve(poses: list[np.ndarray], rng: np.random.Generator, *, hold=(5, 12), trans=(5, 10)) -> np.ndarray:
    """Control curves (n, N_CONTROLS) through key poses, each held and eased into the next."""
    frames = []
    prev = poses[0]
    frames.extend([prev] * int(rng.integers(*hold)))
    for nxt in poses[1:]:
        n = int(rng.integers(*trans))
        w = _ease(np.arange(1, n + 1) / n)[:, None]
        frames.extend(list(prev[None] * (1 - w) + nxt[None] * w))
        frames.extend([nxt] * int(rng.integers(*hold)))
        prev = nxt
    return np.array(frames)


def speech_curve(n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Viseme sequence with coarticulation (Gaussian smoothing of the per-viseme targets)."""
    names = list(VISEMES)
    frames = []
    while len(frames) < n_frames + 20:
        v = names[int(rng.integers(len(names)))]
        frames.extend([_pose(**{k: x * rng.uniform(0.8, 1.2) for k, x in VISEMES[v].items()})]
                      * int(rng.integers(3, 7)))
    C = gaussian_filter1d(np.array(frames[:n_frames + 20]), sigma=1.6, axis=0)[10:10 + n_frames]
    return np.clip(C, 0, 1)


def performance(families: list[str], n_frames: int, rng: np.random.Generator, *,
                poses: tuple[int, int] = (2, 4), hold: tuple[int, int] = (5, 12),
                trans: tuple[int, int] = (5, 10), scripted: bool = False) -> tuple[np.ndarray, list[str]]:
    """Control curves (n_frames, N_CONTROLS) and per-frame categories for a take.

    The take cycles through ``families``; each contributes key poses (or a viseme sequence for
    ``speech``); the take starts and ends at the neutral pose. ``scripted`` (a training session
    directed from a script): the rolling key poses walk through :func:`roll_script`, so a short
    rolling take rolls each lip in and out within its first two poses; otherwise they are a random draw.
    """
    if n_frames < 4:
        raise InputError(f"a take needs at least 4 frames, got {n_frames}")
    for f in families:
        if f not in FAMILIES:
            raise InputError(f"unknown performance family '{f}'; valid: {', '.join(FAMILIES)}")
    parts, fam_of = [], []
    neutral = np.zeros(fm.N_CONTROLS)
    k = 0
    total = 0
    script: list[tuple[str, str]] = []
    while total < n_frames:
        fam = families[k % len(families)]
        k += 1
        if fam == "speech":
            seg = speech_curve(int(rng.integers(12, 24) * poses[1] // 2), rng)
            seg = np.concatenate([keyframe_curve([neutral, seg[0]], rng, hold=(1, 2)), seg,
                                  keyframe_curve([seg[-1], neutral], rng, hold=(1, 2))])
        elif scripted and fam == "rolling":
            if not script:
                script.extend(roll_script(rng))
            keys = [neutral]
            for _ in range(int(rng.integers(*poses))):
                keys.append(sample_pose(fam, rng, roll=script.pop(0)))
                if not script:
                    script.extend(roll_script(rng))
            keys.append(neutral)
            seg = keyframe_curve(keys, rng, hold=hold, trans=trans)
        else:
            keys = [neutral] + [sample_pose(fam, rng) for _ in range(int(rng.integers(*poses)))] + [neutral]
            seg = keyframe_curve(keys, rng, hold=hold, trans=trans)
        parts.append(seg)
        fam_of += [fam] * len(seg)
        total += len(seg)
    C = np.concatenate(parts)[:n_frames]
    fam_of = fam_of[:n_frames]
    # low-pass jitter: nobody holds a pose perfectly still
    jitter = gaussian_filter1d(rng.normal(0, 0.03, C.shape), sigma=2.0, axis=0)
    active = C > 0.02
    C = np.clip(C + jitter * active, 0, 1)
    C[:, I["sticky"]] = np.round(C[:, I["sticky"]], 2)
    return C, [categorize(c, f) for c, f in zip(C, fam_of)]


def categorize(c: np.ndarray, family: str = "") -> str:
    """Category of one frame from its controls (priority: sticky > rolling > pucker > press > smile)."""
    roll = max(c[I["roll_in_upper"]], c[I["roll_in_lower"]], c[I["roll_out_upper"]], c[I["roll_out_lower"]])
    if c[I["sticky"]] > 0.3 and c[I["jaw_open"]] > 0.15:
        return "sticky"
    if roll > 0.4:
        return "rolling"
    if max(c[I["pucker"]], c[I["funnel"]]) > 0.4:
        return "pucker"
    if family == "speech":
        return "speech"
    if max(c[I["press"]], c[I["puff"]]) > 0.4:
        return "press"
    if max(c[I[k]] for k in ("smile_L", "smile_R", "frown_L", "frown_R", "smirk_L", "smirk_R",
                              "stretch_L", "stretch_R")) > 0.35:
        return "smile"
    if c.max() < 0.15:
        return "neutral"
    return "other"


def head_motion(n_frames: int, rng: np.random.Generator, *, rot_deg: float = 4.0, trans_cm: float = 0.8,
                smooth: float = 12.0) -> np.ndarray:
    """Smooth random rigid head motion: (n_frames, 4, 4) face-space → world transforms (rotation about
    the head centre, translation), with ~``rot_deg`` degrees and ~``trans_cm`` cm amplitude."""
    from scipy.spatial.transform import Rotation

    def walk(scale, dims):
        x = gaussian_filter1d(rng.normal(0, 1, (n_frames + 60, dims)), sigma=smooth, axis=0)[30:30 + n_frames]
        x /= max(np.abs(x).max(), 1e-9)
        return x * scale

    rv = np.deg2rad(walk(rot_deg, 3)) * np.array([1.0, 1.0, 0.5])
    tr = walk(trans_cm, 3)
    R = Rotation.from_rotvec(rv).as_matrix()
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = fm.HEAD_CENTRE - np.einsum("fij,j->fi", R, fm.HEAD_CENTRE) + tr
    return T
