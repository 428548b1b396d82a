"""The protocol registry: what a protocol is (a runner and the TOML keys it reads), how a protocol
file is loaded and checked, and which model a method uses on a subject.

Protocol runners live in :mod:`liplab.evaluation.protocols` (the paper's tables),
:mod:`liplab.evaluation.ladder` and the study modules; each registers itself with :func:`protocol`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from liplab.errors import InputError
from liplab.evaluation.experiments import ModelSpec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def protocol_names() -> list[str]:
    """The protocols liplab ships (``liplab evaluate all`` runs them in this order)."""
    from liplab.resources import protocol_names as names

    return names()
#: keys every protocol TOML may have; a protocol declares its own on top (:func:`protocol`)
COMMON_KEYS = frozenset({"protocol", "title", "description", "paper", "paper_note"})


class ProtocolSkipped(InputError):
    """The protocol cannot apply to this dataset (no truth, no outdoor takes, one subject only...):
    reported as skipped with the reason, not as a failure."""


@dataclass(frozen=True)
class Protocol:
    name: str
    run: Callable
    keys: frozenset


PROTOCOLS: dict[str, Protocol] = {}


def protocol(name: str, *keys: str):
    """Declare a protocol runner ``fn(proto, ds, exp) -> (markdown, table, per-frame errors or None)``
    and the TOML keys it reads."""
    def register(fn):
        PROTOCOLS[name] = Protocol(name, fn, COMMON_KEYS | frozenset(keys))
        return fn
    return register


METHOD_LABELS = {"base": "Base (tracker)", "contour": "Contour (model-based)", "ps": "Ours (PS)",
                 "ms": "Ours (MS)", "gr": "Ours (GR)"}


def load_protocol(name_or_path: str) -> dict:
    from liplab.resources import protocol_dir

    p = Path(name_or_path)
    if not p.suffix:
        p = protocol_dir() / f"{name_or_path}.toml"
    if not p.is_file():
        raise InputError(f"protocol {name_or_path} not found; available: {', '.join(protocol_names())}")
    try:
        proto = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{p}: not valid TOML ({err})") from None
    if proto.get("protocol") not in PROTOCOLS:
        raise InputError(f"{p}: protocol = {proto.get('protocol')!r} is not one of {', '.join(PROTOCOLS)}")
    unknown = sorted(set(proto) - PROTOCOLS[proto["protocol"]].keys)
    if unknown:
        raise InputError(f"{p}: unknown key(s) {', '.join(unknown)} for protocol {proto['protocol']}")
    proto.setdefault("title", proto["protocol"])
    proto["_path"] = str(p)
    return proto



def model_for(method: str, subject: str, specs: dict) -> ModelSpec | None:
    """The model a learned method uses on a subject's takes: PS its own (None if it has no training
    takes), MS the multi-person one, GR the one trained without the subject (for subjects never
    trained on, ``gr:all``: GR trained on every training subject, or MS when the specs have no
    ``gr:all``); None for base and contour."""
    if method == "ps":
        return specs.get(f"ps:{subject}")
    if method == "ms":
        return specs.get("ms")
    if method == "gr":
        ms = specs.get("ms")
        if f"gr:{subject}" in specs:
            return specs[f"gr:{subject}"]
        if ms is not None and subject in ms.subjects:
            return None
        return specs.get("gr:all", ms)
    if method in ("base", "contour"):
        return None
    raise InputError(f"unknown method {method!r}; use base, contour, ps, ms, gr")


