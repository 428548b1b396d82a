"""Dataset recipes (``datasets/*.toml``): parse, validate, and expand into a take plan.

A recipe names the subjects (identity and style parameters, studio lighting, whether they are
used for training and captured outdoors), the per-profile sizes, and the studio/outdoor capture
conditions. Unknown keys, out-of-range values and unknown profiles are refused with one line.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from liplab.errors import InputError
from liplab.synth import face as fm

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PROFILE_KEYS = {"hq_resolution", "mono_size", "train_frames", "train_takes", "test_frames", "test_takes",
                "outdoor_frames", "rig_images"}
SUBJECT_META_KEYS = {"train", "lighting", "outdoor"}
TOP_KEYS = {"name", "seed", "fps", "profiles", "subjects", "outdoor", "studio"}
CONDITION_KEYS = {"studio": {"head_rot_deg", "head_trans_cm", "tattoo", "tattoo_style", "lighting", "camera"},
                  "outdoor": {"head_rot_deg", "head_trans_cm", "tattoo", "tattoo_style", "lighting", "camera"}}


@dataclass
class SubjectSpec:
    name: str
    identity: fm.Identity
    train: bool
    lighting: str
    outdoor: bool


@dataclass
class TakeSpec:
    """One take to generate."""

    subject: str
    name: str
    kind: str                 # "reference" | "train" | "test" | "outdoor" | "calibration"
    families: list[str]
    n_frames: int
    condition: str            # "studio" | "outdoor"
    lighting: str
    seed: tuple = ()


@dataclass
class Recipe:
    name: str
    seed: int
    fps: float
    profile: str
    sizes: dict
    subjects: dict[str, SubjectSpec]
    conditions: dict
    text: str = ""
    path: Path | None = None
    takes: list[TakeSpec] = field(default_factory=list)


def _check_keys(d: dict, allowed: set, where: str) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(sorted(allowed))}")


def load_recipe(path: str | Path, profile: str = "default") -> Recipe:
    """Parse and validate a recipe and expand its take plan for ``profile``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"recipe not found: {path}")
    text = path.read_text()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: not valid TOML ({err})") from None
    return parse_recipe(raw, profile, text=text, path=path)


def parse_recipe(raw: dict, profile: str, *, text: str = "", path: Path | None = None) -> Recipe:
    where = str(path or "recipe")
    _check_keys(raw, TOP_KEYS, where)
    for k in ("profiles", "subjects"):
        if k not in raw:
            raise InputError(f"{where}: missing [{k}] table")
    profiles = raw["profiles"]
    if profile not in profiles:
        raise InputError(f"{where}: profile '{profile}' does not exist; available: {', '.join(profiles)}")
    sizes = dict(profiles[profile])
    _check_keys(sizes, PROFILE_KEYS, f"{where} [profiles.{profile}]")
    missing = sorted(PROFILE_KEYS - set(sizes))
    if missing:
        raise InputError(f"{where} [profiles.{profile}]: missing key(s) {', '.join(missing)}")
    if sizes["hq_resolution"] not in ("quick", "default", "paper"):
        raise InputError(f"{where} [profiles.{profile}]: hq_resolution must be quick, default or paper")
    for k in ("train_frames", "test_frames", "outdoor_frames", "test_takes"):
        if not isinstance(sizes[k], int) or sizes[k] < (0 if k == "test_takes" else 4):
            raise InputError(f"{where} [profiles.{profile}]: {k} = {sizes[k]!r} must be an integer >= 4")
    w, h = sizes["mono_size"]
    if not (64 <= w <= 4096 and 64 <= h <= 4096):
        raise InputError(f"{where} [profiles.{profile}]: mono_size {w}x{h} out of range")
    from liplab.synth.performance import FAMILIES

    for fam in sizes["train_takes"]:
        if fam not in FAMILIES:
            raise InputError(f"{where}: unknown take family '{fam}'; valid: {', '.join(FAMILIES)}")
    conditions = {}
    for cond in ("studio", "outdoor"):
        c = dict(raw.get(cond, {}))
        _check_keys(c, CONDITION_KEYS[cond], f"{where} [{cond}]")
        conditions[cond] = c
    from liplab.synth.lighting import PRESETS

    subjects = {}
    for name, d in raw["subjects"].items():
        d = dict(d)
        meta = {k: d.pop(k) for k in list(d) if k in SUBJECT_META_KEYS}
        try:
            ident = fm.Identity.from_dict({"name": name, **d})
        except TypeError as err:
            raise InputError(f"{where} [subjects.{name}]: {err}") from None
        lighting = meta.get("lighting", "studio")
        if lighting not in PRESETS:
            raise InputError(f"{where} [subjects.{name}]: unknown lighting '{lighting}'; valid: {', '.join(PRESETS)}")
        subjects[name] = SubjectSpec(name=name, identity=ident, train=bool(meta.get("train", True)),
                                     lighting=lighting, outdoor=bool(meta.get("outdoor", False)))
    out_light = conditions["outdoor"].get("lighting", ["outdoor_sun"])
    for lt in out_light:
        if lt not in PRESETS:
            raise InputError(f"{where} [outdoor]: unknown lighting '{lt}'; valid: {', '.join(PRESETS)}")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"{where}: seed must be a non-negative integer")
    fps = float(raw.get("fps", 30.0))
    if not (1.0 <= fps <= 1000.0):
        raise InputError(f"{where}: fps = {fps} out of range")
    rec = Recipe(name=str(raw.get("name", path.stem if path else "dataset")), seed=seed, fps=fps, profile=profile,
                 sizes=sizes, subjects=subjects, conditions=conditions, text=text, path=path)
    rec.takes = take_plan(rec)
    return rec


def take_plan(rec: Recipe) -> list[TakeSpec]:
    """Every take of the dataset, in a fixed order (which fixes the random streams)."""
    plan = []
    sz = rec.sizes
    out_light = rec.conditions["outdoor"].get("lighting", ["outdoor_sun"])
    # test takes: every hard phenomenon appears in every subject's test set, next to easy frames
    test_mix = [["rolling", "pucker", "speech"], ["sticky", "pucker", "rolling", "neutral"],
                ["speech", "smile", "rolling", "sticky"], ["pucker", "press", "speech", "sticky"]]
    for si, (name, sub) in enumerate(rec.subjects.items()):
        plan.append(TakeSpec(name, "reference", "reference", [], 1, "studio", sub.lighting, (si, 0)))
        if sub.train:
            for ti, fam in enumerate(sz["train_takes"]):
                plan.append(TakeSpec(name, f"train_{ti + 1:02d}_{fam}", "train", [fam], sz["train_frames"],
                                     "studio", sub.lighting, (si, 1, ti)))
        for ti in range(sz["test_takes"]):
            plan.append(TakeSpec(name, f"test_{ti + 1:02d}", "test", test_mix[ti % len(test_mix)],
                                 sz["test_frames"], "studio", sub.lighting, (si, 2, ti)))
        if sub.outdoor:
            for ti, lt in enumerate(out_light):
                plan.append(TakeSpec(name, f"outdoor_{ti + 1:02d}", "outdoor", test_mix[(ti + 1) % len(test_mix)],
                                     sz["outdoor_frames"], "outdoor", lt, (si, 3, ti)))
            if sub.train:
                # calibration takes in each outdoor light: labelled, never evaluated (the outdoor contour
                # detectors learn from them, not from the outdoor takes they are measured on)
                for ti, lt in enumerate(out_light):
                    plan.append(TakeSpec(name, f"calib_{lt}", "calibration", test_mix[ti % len(test_mix)],
                                         max(8, sz["outdoor_frames"] // 2), "outdoor", lt, (si, 4, ti)))
    return plan
