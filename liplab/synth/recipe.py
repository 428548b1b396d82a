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


# Largest take and dataset a recipe may ask for: far beyond the paper profile (118 training frames per take,
# ~3,300 training shapes), small enough to be refused before hours of rendering fill a disk.
MAX_TAKE_FRAMES = 20_000
MAX_DATASET_FRAMES = 200_000


def _is_number(v) -> bool:
    import math

    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _table(v, where: str) -> dict:
    if not isinstance(v, dict):
        raise InputError(f"{where} must be a table ([...] section of key = value lines), got {v!r}"[:200])
    return v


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
    profiles = _table(raw["profiles"], f"{where}: [profiles]")
    if profile not in profiles:
        raise InputError(f"{where}: profile '{profile}' does not exist; available: {', '.join(profiles)}")
    sizes = dict(_table(profiles[profile], f"{where}: [profiles.{profile}]"))
    _check_keys(sizes, PROFILE_KEYS, f"{where} [profiles.{profile}]")
    missing = sorted(PROFILE_KEYS - set(sizes))
    if missing:
        raise InputError(f"{where} [profiles.{profile}]: missing key(s) {', '.join(missing)}")
    here = f"{where} [profiles.{profile}]"
    if sizes["hq_resolution"] not in ("quick", "default", "paper"):
        raise InputError(f"{here}: hq_resolution = {sizes['hq_resolution']!r} must be quick, default or paper")
    for k in ("train_frames", "test_frames", "outdoor_frames"):
        if not _is_int(sizes[k]) or not 4 <= sizes[k] <= MAX_TAKE_FRAMES:
            raise InputError(f"{here}: {k} = {sizes[k]!r} must be an integer from 4 to {MAX_TAKE_FRAMES:,}")
    if not _is_int(sizes["test_takes"]) or not 0 <= sizes["test_takes"] <= 100:
        raise InputError(f"{here}: test_takes = {sizes['test_takes']!r} must be an integer from 0 to 100")
    if not isinstance(sizes["rig_images"], bool):
        raise InputError(f"{here}: rig_images = {sizes['rig_images']!r} must be true or false")
    ms = sizes["mono_size"]
    if not isinstance(ms, list) or len(ms) != 2 or not all(_is_int(v) for v in ms):
        raise InputError(f"{here}: mono_size = {ms!r} must be two integers [width, height]")
    w, h = ms
    if not (64 <= w <= 4096 and 64 <= h <= 4096):
        raise InputError(f"{here}: mono_size {w}x{h} out of range (64..4096 pixels)")
    if not isinstance(sizes["train_takes"], list) or not all(isinstance(f, str) for f in sizes["train_takes"]):
        raise InputError(f"{here}: train_takes = {sizes['train_takes']!r} must be a list of take family names")
    from liplab.synth.performance import FAMILIES

    for fam in sizes["train_takes"]:
        if fam not in FAMILIES:
            raise InputError(f"{where}: unknown take family '{fam}'; valid: {', '.join(FAMILIES)}")
    conditions = {}
    for cond in ("studio", "outdoor"):
        c = dict(_table(raw.get(cond, {}), f"{where}: [{cond}]"))
        _check_keys(c, CONDITION_KEYS[cond], f"{where} [{cond}]")
        for k in ("head_rot_deg", "head_trans_cm"):
            if k in c and (not _is_number(c[k]) or c[k] < 0):
                raise InputError(f"{where} [{cond}]: {k} = {c[k]!r} must be a non-negative number")
        if "tattoo" in c and not isinstance(c["tattoo"], bool):
            raise InputError(f"{where} [{cond}]: tattoo = {c['tattoo']!r} must be true or false")
        if "tattoo_style" in c and not isinstance(c["tattoo_style"], str):
            raise InputError(f"{where} [{cond}]: tattoo_style = {c['tattoo_style']!r} must be a string")
        if "lighting" in c and (not isinstance(c["lighting"], list) or not all(isinstance(v, str) for v in c["lighting"])):
            raise InputError(f"{where} [{cond}]: lighting = {c['lighting']!r} must be a list of preset names")
        conditions[cond] = c
    from liplab.render.lighting import PRESETS

    subjects = {}
    for name, d in _table(raw["subjects"], f"{where}: [subjects]").items():
        d = dict(_table(d, f"{where}: [subjects.{name}]"))
        meta = {k: d.pop(k) for k in list(d) if k in SUBJECT_META_KEYS}
        _check_identity_types(d, f"{where} [subjects.{name}]")
        try:
            ident = fm.Identity.from_dict({"name": name, **d})
        except TypeError as err:
            raise InputError(f"{where} [subjects.{name}]: {err}") from None
        for k in ("train", "outdoor"):
            if k in meta and not isinstance(meta[k], bool):
                raise InputError(f"{where} [subjects.{name}]: {k} = {meta[k]!r} must be true or false")
        lighting = meta.get("lighting", "studio")
        if not isinstance(lighting, str) or lighting not in PRESETS:
            raise InputError(f"{where} [subjects.{name}]: unknown lighting '{lighting}'; valid: {', '.join(PRESETS)}")
        subjects[name] = SubjectSpec(name=name, identity=ident, train=bool(meta.get("train", True)),
                                     lighting=lighting, outdoor=bool(meta.get("outdoor", False)))
    out_light = conditions["outdoor"].get("lighting", ["outdoor_sun"])
    for lt in out_light:
        if lt not in PRESETS:
            raise InputError(f"{where} [outdoor]: unknown lighting '{lt}'; valid: {', '.join(PRESETS)}")
    seed = raw.get("seed", 0)
    if not _is_int(seed) or seed < 0:
        raise InputError(f"{where}: seed = {seed!r} must be a non-negative integer")
    fps = raw.get("fps", 30.0)
    if not _is_number(fps) or not (1.0 <= fps <= 1000.0):
        raise InputError(f"{where}: fps = {fps!r} must be a number from 1 to 1000")
    fps = float(fps)
    if "name" in raw and not isinstance(raw["name"], str):
        raise InputError(f"{where}: name = {raw['name']!r} must be a string")
    rec = Recipe(name=str(raw.get("name", path.stem if path else "dataset")), seed=seed, fps=fps, profile=profile,
                 sizes=sizes, subjects=subjects, conditions=conditions, text=text, path=path)
    rec.takes = take_plan(rec)
    total = sum(t.n_frames for t in rec.takes)
    if total > MAX_DATASET_FRAMES:
        raise InputError(f"{where} [profiles.{profile}]: {total:,} frames in all; at most {MAX_DATASET_FRAMES:,} "
                         f"can be generated")
    return rec


def _check_identity_types(d: dict, where: str) -> None:
    """Identity values are numbers (colours: three numbers in [0, 1]); the message names the key."""
    for k, v in d.items():
        if k in ("skin_rgb", "lip_rgb"):
            if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) and 0 <= x <= 1 for x in v):
                raise InputError(f"{where}: {k} = {v!r} must be three numbers in [0, 1] (linear RGB)")
        elif not _is_number(v):
            raise InputError(f"{where}: {k} = {v!r} must be a number"[:200])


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
