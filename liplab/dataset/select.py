"""Choosing takes from the command line: ``DATASET``, ``DATASET/SUBJECT`` or ``DATASET/SUBJECT/TAKE``,
narrowed by ``--subjects`` and ``--takes`` (comma-separated names or shell patterns such as ``train_*``)."""

from __future__ import annotations

import fnmatch
from pathlib import Path

from liplab.errors import InputError


def select_names(names: list[str], wanted: list[str] | None, what: str, owner: str) -> list[str]:
    """``names`` narrowed to ``wanted`` (exact names, in the order of ``names``; all when empty).

    InputError naming the unknown ones, e.g. "dataset X has no subject(s) S9 (has: S1, S2)".
    """
    if not wanted:
        return names
    unknown = [w for w in wanted if w not in names]
    if unknown:
        raise InputError(f"{owner} has no {what} {', '.join(unknown)} (has: {', '.join(names) or 'none'})")
    return [n for n in names if n in wanted]


def split_target(target: str | Path) -> tuple[Path, str | None, str | None]:
    """Split ``DATASET[/SUBJECT[/TAKE]]`` (or a path to a take's .usdc) into its parts."""
    p = Path(target)
    if p.suffix == ".usdc" and p.is_file():
        return p.parent.parent, p.parent.name, p.stem
    for depth in (0, 1, 2):
        root = p if depth == 0 else p.parents[depth - 1]
        if (root / "dataset.usda").is_file():
            rest = p.parts[len(root.parts):]
            return root, (rest[0] if len(rest) > 0 else None), (rest[1] if len(rest) > 1 else None)
    raise InputError(f"{target}: not a liplab dataset (no dataset.usda here or up to two folders above)")


def resolve_target(target: str | Path) -> tuple[str, Path]:
    """What ``target`` names, as ``(kind, path)``: ``("dataset", folder)``, ``("subject", folder)``,
    ``("take", file.usdc)`` or ``("usd", file)`` (another USD layer).

    The forms ``info``, ``validate`` and ``export`` accept: ``DATASET``, ``DATASET/SUBJECT``,
    ``DATASET/SUBJECT/TAKE`` with or without ``.usdc``, and a ``dataset.usda`` / ``subject.usda`` file.
    """
    p = Path(target)
    if not p.exists():
        as_take = Path(f"{p}.usdc")  # not with_suffix: take names may hold dots ("take.v2")
        if p.suffix != ".usdc" and as_take.is_file():
            return "take", as_take
        if p.suffix == ".usdc":
            raise InputError(f"take file not found: {target}")
        # inside a dataset: say which subject or take it lacks, and what it has
        from liplab.dataset.dataset import Dataset

        if (p.parent / "dataset.usda").is_file():
            Dataset.open(p.parent).subject(p.name)
        elif (p.parent.parent / "dataset.usda").is_file():
            Dataset.open(p.parent.parent).subject(p.parent.name).take(p.name)
        raise InputError(f"not found: {target} (expected DATASET, DATASET/SUBJECT or DATASET/SUBJECT/TAKE)")
    if p.is_file():
        if p.name == "dataset.usda":
            return "dataset", p.parent
        if p.name == "subject.usda":
            return "subject", p.parent
        if p.suffix == ".usdc":
            return "take", p
        if p.suffix in (".usd", ".usda", ".usdz"):
            return "usd", p
        raise InputError(f"{target} is not a dataset, subject folder, take or USD file")
    if (p / "dataset.usda").is_file():
        return "dataset", p
    if (p / "subject.usda").is_file():
        return "subject", p
    if Path(f"{p}.usdc").is_file():
        return "take", Path(f"{p}.usdc")
    raise InputError(f"{target} is not a liplab dataset (no dataset.usda) or subject folder (no subject.usda)")


def _patterns(spec: str | None) -> list[str] | None:
    if spec is None:
        return None
    pats = [s.strip() for s in str(spec).split(",") if s.strip()]
    return pats or None


def select_takes(target: str | Path, *, subjects: str | None = None, takes: str | None = None,
                 kinds: tuple[str, ...] | None = None):
    """(dataset, [(subject, take_name), ...]) matching the target and the filters, in natural order.

    ``kinds`` keeps only takes whose role in the dataset's manifest (reference / train / test / outdoor
    / calibration: :meth:`Dataset.manifest`, derived from the take's ``kind`` attribute or name when
    no manifest is stored) is listed. Filters that match nothing raise InputError naming what exists.
    """
    from liplab.dataset import Dataset

    root, subj, take = split_target(target)
    ds = Dataset.open(root)
    all_subjects = ds.subjects()
    s_pats = [subj] if subj else _patterns(subjects)
    chosen_subjects = [s for s in all_subjects if s_pats is None or any(fnmatch.fnmatchcase(s, p) for p in s_pats)]
    # a plain name (no pattern) that is not there is a typo to name, even when other names match
    unknown = [p for p in (s_pats or []) if not any(c in p for c in "*?[") and p not in all_subjects]
    if unknown:
        raise InputError(f"dataset {ds.root} has no subject(s) {', '.join(unknown)} "
                         f"(has: {', '.join(all_subjects) or 'none'})")
    if not chosen_subjects:
        raise InputError(f"no subject matches {','.join(s_pats)}; the dataset has {', '.join(all_subjects) or 'none'}")
    t_pats = [take] if take else _patterns(takes)
    manifest = ds.manifest() if kinds is not None else None
    out = []
    for s in chosen_subjects:
        sub = ds.subject(s)
        for t in sub.takes():
            if t_pats is not None and not any(fnmatch.fnmatchcase(t, p) for p in t_pats):
                continue
            if kinds is not None and manifest.takes.get((s, t)) is not None and manifest.role(s, t) not in kinds:
                continue
            out.append((sub, t))
    if not out:
        raise InputError(f"no take matches subjects {','.join(s_pats or ['*'])} and takes {','.join(t_pats or ['*'])}")
    return ds, out
