"""The dataset manifest: which subjects may be trained on, and what every take is for.

Stages choose their takes by *role*, never by name: ``reference`` (the subject's neutral reference
capture, tracked once for the correspondence), ``train`` (studio takes with truth meshes that the
regressors learn from), ``test`` (held-out takes the corrections are evaluated on), ``outdoor``
(unseen conditions: other light, another camera; evaluated, never trained on) and ``calibration``
(labelled takes of an otherwise unseen condition that the contour detectors learn from, never
evaluated). A take also has a *condition*: its lighting (e.g. ``studio``, ``outdoor_sun``), which
picks the contour detectors. A subject is *trainable* or held out (never trained on: the
generalization protocol's unseen subject).

Stored in the dataset layer ``dataset.usda`` as parallel string/bool arrays on ``/Dataset/Manifest``
(readable in a text editor; subject and take names may hold ``-`` and ``.``, which prim names cannot)::

    def Scope "Manifest" {
        string liplab:format = "liplab-manifest"
        int liplab:version = 1
        string[] liplab:subjects = ["A", "B"]
        bool[] liplab:subjectTrain = [1, 0]
        string[] liplab:takeSubject = ["A", "A"]
        string[] liplab:takeName = ["reference", "take1"]
        string[] liplab:takeRole = ["reference", "train"]
        string[] liplab:takeCondition = ["studio", ""]        # "" = no condition
    }

A dataset without a manifest (made before manifests existed) gets one *derived* from what it has:
a take's role is its ``liplab:kind`` attribute (written by ``liplab synth``), else its name
(``reference``, ``train_*``, ``test_*``, ``outdoor_*``, ``calib_*``), else ``train`` (an imported
take counts as a training take, as the contour stage has always treated it); its condition is its
``liplab:lighting`` attribute; a subject is trainable when it has a train take. A stored manifest
that does not mention a take or subject (e.g. one imported later without ``--role``) gets the
derived entry for it, and entries of takes that no longer exist are dropped, so
:meth:`Dataset.manifest` always describes exactly the takes on disk.

Edit it with ``liplab convert manifest dataset.toml --dataset D`` (the TOML layout is
:func:`parse_toml`'s; ``liplab convert manifest --dataset D`` prints the current manifest in it) or
with ``--role`` / ``--condition`` on the converters that create takes.
"""

from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, field
from pathlib import Path

from liplab.errors import InputError

ROLES = ("reference", "train", "test", "outdoor", "calibration")
MANIFEST_FORMAT = "liplab-manifest"
MANIFEST_VERSION = 1
PRIM = "/Dataset/Manifest"
# the naming rules of datasets made before manifests (and of `liplab synth`)
NAME_RULES = (("reference", "reference"), ("train_*", "train"), ("test_*", "test"), ("outdoor_*", "outdoor"),
              ("calib_*", "calibration"))
DEFAULT_ROLE = "train"
_CONDITION_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


@dataclass
class SubjectEntry:
    """A subject of the manifest: ``train`` False holds it out (never trained on)."""

    train: bool = True


@dataclass
class TakeEntry:
    """A take of the manifest: its role (one of :data:`ROLES`) and condition (lighting), or None."""

    role: str
    condition: str | None = None


@dataclass
class Manifest:
    """Subjects (trainable or held out) and the role and condition of every take.

    ``takes`` is keyed by ``(subject, take)``. Build one by hand, with :func:`parse_toml`, or get a
    dataset's with :meth:`liplab.dataset.Dataset.manifest`.
    """

    subjects: dict[str, SubjectEntry] = field(default_factory=dict)
    takes: dict[tuple[str, str], TakeEntry] = field(default_factory=dict)

    def role(self, subject: str, take: str) -> str:
        """Role of a take; InputError when the manifest does not have it."""
        entry = self.takes.get((subject, take))
        if entry is None:
            raise InputError(f"the manifest has no take {subject}/{take}")
        return entry.role

    def condition(self, subject: str, take: str) -> str | None:
        entry = self.takes.get((subject, take))
        if entry is None:
            raise InputError(f"the manifest has no take {subject}/{take}")
        return entry.condition

    def takes_with(self, role: str, subjects=None) -> list[tuple[str, str]]:
        """(subject, take) pairs of ``role`` (of ``subjects`` only, when given), in manifest order."""
        check_role(role)
        wanted = None if subjects is None else set([subjects] if isinstance(subjects, str) else subjects)
        return [key for key, e in self.takes.items() if e.role == role and (wanted is None or key[0] in wanted)]

    def trainable_subjects(self) -> list[str]:
        """Subjects that may be trained on (``train = true``), in manifest order."""
        return [s for s, e in self.subjects.items() if e.train]

    def held_out_subjects(self) -> list[str]:
        return [s for s, e in self.subjects.items() if not e.train]

    def conditions(self) -> list[str]:
        """The distinct conditions of the takes, sorted."""
        return sorted({e.condition for e in self.takes.values() if e.condition is not None})

    def copy(self) -> "Manifest":
        return Manifest({s: SubjectEntry(e.train) for s, e in self.subjects.items()},
                        {k: TakeEntry(e.role, e.condition) for k, e in self.takes.items()})


# ---------------------------------------------------------------------- checks
def check_role(role: str) -> str:
    if role not in ROLES:
        raise InputError(f"unknown take role {role!r}: use one of {', '.join(ROLES)}")
    return role


def check_condition(condition) -> str | None:
    if condition is None:
        return None
    if not isinstance(condition, str) or not _CONDITION_RE.match(condition):
        raise InputError(f"condition {condition!r} is not a valid lighting name (letters, digits, '_', '-', '.'; "
                         f"e.g. studio or outdoor_sun)")
    return condition


def check_against(manifest: Manifest, dataset) -> None:
    """InputError (one line) when ``manifest`` names a subject or take the dataset does not have, has an
    unknown role, or gives a subject more than one reference take."""
    if not isinstance(manifest, Manifest):
        raise InputError(f"a manifest must be a liplab.dataset.manifest.Manifest, got {type(manifest).__name__}")
    have = dataset.subjects()
    takes_of: dict[str, list[str]] = {}
    for s, e in manifest.subjects.items():
        if s not in have:
            raise InputError(f"the manifest names subject {s!r}, which dataset {dataset.root} does not have "
                             f"(has: {', '.join(have) or 'none'})")
        if not isinstance(e, SubjectEntry) or not isinstance(e.train, bool):
            raise InputError(f"manifest subject {s}: train must be true or false")
    refs: dict[str, str] = {}
    for (s, t), e in manifest.takes.items():
        if s not in have:
            raise InputError(f"the manifest names take {s}/{t} of subject {s!r}, which dataset {dataset.root} "
                             f"does not have (has: {', '.join(have) or 'none'})")
        if s not in takes_of:
            takes_of[s] = dataset.subject(s).takes()
        takes = takes_of[s]
        if t not in takes:
            raise InputError(f"the manifest names take {s}/{t}, which does not exist ({dataset.root / s / (t + '.usdc')}"
                             f"; subject {s} has: {', '.join(takes) or 'no takes'})")
        if not isinstance(e, TakeEntry):
            raise InputError(f"manifest take {s}/{t}: not a TakeEntry")
        check_role(e.role)
        check_condition(e.condition)
        if e.role == "reference":
            if s in refs:
                raise InputError(f"subject {s} has two reference takes in the manifest ({refs[s]} and {t}); a "
                                 f"subject has one reference capture")
            refs[s] = t


# ---------------------------------------------------------------------- derivation
def role_from_name(take: str) -> str | None:
    for pattern, role in NAME_RULES:
        if fnmatch.fnmatchcase(take, pattern):
            return role
    return None


def derive_take(take) -> TakeEntry:
    """The entry of a take without a manifest entry: ``liplab:kind``, else its name, else ``train``;
    condition from ``liplab:lighting``."""
    kind = _attr(take, "kind")
    role = kind if kind in ROLES else (role_from_name(take.name) or DEFAULT_ROLE)
    lighting = _attr(take, "lighting")
    condition = lighting if isinstance(lighting, str) and _CONDITION_RE.match(lighting) else None
    return TakeEntry(role, condition)


def _attr(take, name: str):
    try:
        return take.read_attribute("", name)
    except InputError:
        return None


def derive(dataset, stored: Manifest | None = None) -> Manifest:
    """The manifest of ``dataset``: ``stored`` entries for what exists, derived entries for the rest."""
    stored = stored or Manifest()
    out = Manifest()
    # subjects and takes in the dataset's (natural) order, whatever order the stored manifest has
    for s in dataset.subjects():
        subj = dataset.subject(s)
        for t in subj.takes():
            entry = stored.takes.get((s, t))
            if entry is None:
                try:
                    entry = derive_take(subj.take(t))
                except InputError:  # an unreadable take: its name still says what it is
                    entry = TakeEntry(role_from_name(t) or DEFAULT_ROLE)
            out.takes[(s, t)] = TakeEntry(entry.role, entry.condition)
        if s in stored.subjects:
            out.subjects[s] = SubjectEntry(stored.subjects[s].train)
        else:
            out.subjects[s] = SubjectEntry(any(e.role == "train" for (ss, _), e in out.takes.items() if ss == s))
    return out


# ---------------------------------------------------------------------- the dataset layer
def read_stored(dataset) -> Manifest | None:
    """The manifest stored in ``dataset.usda`` (as stored: it may name takes deleted since), or None."""
    stage = dataset._stage()
    prim = stage.GetPrimAtPath(PRIM)
    if not prim:
        return None
    where = f"{dataset.root / 'dataset.usda'} {PRIM}"

    def arr(name, kind=str):
        attr = prim.GetAttribute(f"liplab:{name}")
        value = attr.Get() if attr else None
        return [kind(v) for v in value] if value is not None else []

    version = prim.GetAttribute("liplab:version").Get() if prim.GetAttribute("liplab:version") else None
    if version != MANIFEST_VERSION:
        raise InputError(f"{where}: manifest version {version} is not {MANIFEST_VERSION} (made by another liplab?)")
    subjects, train = arr("subjects"), arr("subjectTrain", bool)
    ts, tn, tr, tc = arr("takeSubject"), arr("takeName"), arr("takeRole"), arr("takeCondition")
    if len(subjects) != len(train) or not len(ts) == len(tn) == len(tr) == len(tc):
        raise InputError(f"{where}: the manifest arrays have different lengths (edited by hand?)")
    m = Manifest({s: SubjectEntry(b) for s, b in zip(subjects, train)})
    for s, t, r, c in zip(ts, tn, tr, tc):
        if r not in ROLES:
            raise InputError(f"{where}: take {s}/{t} has unknown role {r!r} (use one of {', '.join(ROLES)})")
        m.takes[(s, t)] = TakeEntry(r, c or None)
    return m


def write(dataset, manifest: Manifest) -> None:
    """Store ``manifest`` in the dataset layer (checked first; atomic; under the dataset's folder lock)."""
    from pxr import Sdf, UsdGeom, Vt

    from liplab.dataset._layer import folder_lock

    check_against(manifest, dataset)
    with folder_lock(dataset.root):
        stage = dataset._stage()
        if stage.GetPrimAtPath(PRIM):
            stage.RemovePrim(PRIM)
        prim = UsdGeom.Scope.Define(stage, PRIM).GetPrim()
        S, A = Sdf.ValueTypeNames.String, Sdf.ValueTypeNames.StringArray
        prim.CreateAttribute("liplab:format", S).Set(MANIFEST_FORMAT)
        prim.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(MANIFEST_VERSION)
        prim.CreateAttribute("liplab:subjects", A).Set(Vt.StringArray(list(manifest.subjects)))
        prim.CreateAttribute("liplab:subjectTrain", Sdf.ValueTypeNames.BoolArray).Set(
            Vt.BoolArray([bool(e.train) for e in manifest.subjects.values()]))
        keys = list(manifest.takes)
        prim.CreateAttribute("liplab:takeSubject", A).Set(Vt.StringArray([s for s, _ in keys]))
        prim.CreateAttribute("liplab:takeName", A).Set(Vt.StringArray([t for _, t in keys]))
        prim.CreateAttribute("liplab:takeRole", A).Set(Vt.StringArray([manifest.takes[k].role for k in keys]))
        prim.CreateAttribute("liplab:takeCondition", A).Set(
            Vt.StringArray([manifest.takes[k].condition or "" for k in keys]))
        dataset._file.save(stage.GetRootLayer())


def update_take(dataset, subject: str, take: str, *, role: str | None = None, condition: str | None = None) -> Manifest:
    """Set the role and/or condition of one take and store it; returns :meth:`Dataset.manifest` after.

    Only this take's entry is added to the *stored* manifest: a subject whose trainability was never
    declared stays derived (trainable once it has a train take), so importing a test take first and a
    train take later does not leave the subject held out by accident.
    """
    if role is not None:
        check_role(role)
    check_condition(condition)
    from liplab.dataset._layer import folder_lock

    if take not in (dataset.subject(subject).takes() if subject in dataset.subjects() else []):
        raise InputError(f"dataset {dataset.root} has no take {subject}/{take}")
    # read, change and write under the dataset's lock (re-entered by write): two conversions setting the
    # roles of two takes at once must not lose one of them
    with folder_lock(dataset.root):
        current = dataset.manifest().takes[(subject, take)]
        stored = prune(read_stored(dataset) or Manifest(), dataset)
        stored.takes[(subject, take)] = TakeEntry(role or current.role,
                                                  condition if condition is not None else current.condition)
        dataset.set_manifest(stored)
    return dataset.manifest()


def prune(manifest: Manifest, dataset) -> Manifest:
    """``manifest`` without the subjects and takes ``dataset`` no longer has."""
    have = {s: set(dataset.subject(s).takes()) for s in dataset.subjects()}
    return Manifest({s: e for s, e in manifest.subjects.items() if s in have},
                    {k: e for k, e in manifest.takes.items() if k[0] in have and k[1] in have[k[0]]})


def dataset_has_stored(dataset) -> bool:
    stage = dataset._stage()
    return bool(stage.GetPrimAtPath(PRIM))


# ---------------------------------------------------------------------- TOML
TOML_EXAMPLE = """\
# liplab dataset manifest: `liplab convert manifest dataset.toml --dataset mydata`
[subjects.A]
train = true                     # trainable; false holds the subject out (never trained on);
                                 # left out: trainable when the subject has a train take

[subjects.A.takes]
reference = { role = "reference", condition = "studio" }
take1     = { role = "train",     condition = "studio" }
take2     = "test"               # shorthand: the role alone

[subjects.B]
train = false
takes.phone1 = { role = "outdoor", condition = "outdoor_sun" }
"""


def parse_toml(text: str, source: str = "manifest") -> Manifest:
    """A manifest from TOML: ``[subjects.<S>]`` tables with ``train`` (bool; when absent, the subject is
    trainable if it has a train take) and ``takes``
    (a table: take name -> role string, or ``{role, condition}``). Roles: :data:`ROLES`. Unknown keys are
    refused (a typo must not silently change what is trained on)."""
    import tomllib

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{source} is not valid TOML ({err})") from None
    unknown = set(doc) - {"subjects"}
    if unknown:
        raise InputError(f"{source}: unknown top-level key(s) {', '.join(sorted(unknown))} (expected [subjects.<name>])")
    subjects = doc.get("subjects", {})
    if not isinstance(subjects, dict) or not subjects:
        raise InputError(f"{source}: no [subjects.<name>] tables")
    m = Manifest()
    for s, table in subjects.items():
        where = f"{source} [subjects.{s}]"
        if not isinstance(table, dict):
            raise InputError(f"{where} must be a table")
        bad = set(table) - {"train", "takes"}
        if bad:
            raise InputError(f"{where}: unknown key(s) {', '.join(sorted(bad))} (expected train, takes)")
        if "train" in table:  # not given: derived (trainable when the subject has a train take)
            if not isinstance(table["train"], bool):
                raise InputError(f"{where}: train = {table['train']!r} must be true or false")
            m.subjects[s] = SubjectEntry(table["train"])
        takes = table.get("takes", {})
        if not isinstance(takes, dict):
            raise InputError(f"{where}: takes must be a table of take name = role")
        for t, value in takes.items():
            here = f"{where} take {t}"
            if isinstance(value, str):
                value = {"role": value}
            if not isinstance(value, dict):
                raise InputError(f"{here}: expected a role string or {{ role = ..., condition = ... }}")
            bad = set(value) - {"role", "condition"}
            if bad:
                raise InputError(f"{here}: unknown key(s) {', '.join(sorted(bad))} (expected role, condition)")
            if "role" not in value:
                raise InputError(f"{here}: missing role (one of {', '.join(ROLES)})")
            try:
                m.takes[(s, t)] = TakeEntry(check_role(value["role"]), check_condition(value.get("condition")))
            except InputError as err:
                raise InputError(f"{here}: {err}") from None
    return m


def to_toml(manifest: Manifest, *, header: str = "") -> str:
    """TOML text :func:`parse_toml` reads back to ``manifest``."""
    def q(s: str) -> str:
        return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'

    def key(s: str) -> str:
        return s if re.match(r"^[A-Za-z0-9_-]+$", s) else q(s)

    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    for s, e in manifest.subjects.items():
        lines += ["", f"[subjects.{key(s)}]", f"train = {'true' if e.train else 'false'}"]
        takes = [(t, te) for (ss, t), te in manifest.takes.items() if ss == s]
        if takes:
            lines += ["", f"[subjects.{key(s)}.takes]"]
            for t, te in takes:
                cond = f", condition = {q(te.condition)}" if te.condition is not None else ""
                lines.append(f"{key(t)} = {{ role = {q(te.role)}{cond} }}")
    orphans = [k for k in manifest.takes if k[0] not in manifest.subjects]
    for s in dict.fromkeys(k[0] for k in orphans):
        lines += ["", f"[subjects.{key(s)}.takes]"]
        for (ss, t), te in manifest.takes.items():
            if ss == s:
                cond = f", condition = {q(te.condition)}" if te.condition is not None else ""
                lines.append(f"{key(t)} = {{ role = {q(te.role)}{cond} }}")
    return "\n".join(lines).lstrip("\n") + "\n"


def merge(base: Manifest, update: Manifest) -> Manifest:
    """``base`` with the subjects and takes of ``update`` replaced or added (order: base's, then new)."""
    out = base.copy()
    for s, e in update.subjects.items():
        out.subjects[s] = SubjectEntry(e.train)
    for k, e in update.takes.items():
        out.takes[k] = TakeEntry(e.role, e.condition)
    return out


def import_toml(file, dataset, *, replace: bool = False) -> tuple[Manifest, Manifest]:
    """Read a manifest TOML file and store it in ``dataset``: merged into the stored manifest, or with
    ``replace`` instead of it (what the file does not mention is then derived). Everything is checked
    before the dataset layer is written. Returns (manifest before, manifest after)."""
    file = Path(file)
    if not file.is_file():
        raise InputError(f"manifest file not found: {file}")
    try:
        text = file.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{file} is not a UTF-8 text file (expected a TOML manifest)") from None
    from liplab.dataset._layer import folder_lock

    update = parse_toml(text, str(file))
    check_against(update, dataset)  # the file's own mistakes are named as such, before the merge
    with folder_lock(dataset.root):
        before = dataset.manifest()
        base = Manifest() if replace else prune(read_stored(dataset) or Manifest(), dataset)
        dataset.set_manifest(merge(base, update))
    return before, dataset.manifest()
