"""The ``liplab`` command line: one entry point, one subcommand per stage.

Each subcommand lives in its own module ``liplab/cli/cmd_<name>.py`` that
defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are discovered automatically, so adding a stage never edits this
file. Command modules import heavy libraries (USD, Open3D) inside ``run`` so
``liplab --help`` stays fast.

Errors: a :class:`~liplab.errors.LiplabError` becomes one line on stderr and
exit status 2, and so does a failure of the file system (permission denied, disk
full, read-only mount: an ``OSError``); Ctrl-C and kill (SIGTERM) exit with 130
after the same clean unwinding (temporary files and staging folders removed);
anything unexpected is reported in one line as an internal error
(``LIPLAB_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from liplab import __version__
from liplab.errors import LiplabError, interrupted, request_interrupt, reset_interrupt

# Order in `liplab --help`: the pipeline order. Unknown modules go last.
ORDER = ["synth", "convert", "info", "validate", "inpaint", "contours", "track", "correspond",
         "train", "correct", "evaluate", "reproduce", "export", "bench"]


def _command_modules():
    mods = []
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("cmd_"):
            mods.append(importlib.import_module(f"{__name__}.{info.name}"))
    rank = {name: i for i, name in enumerate(ORDER)}
    mods.sort(key=lambda m: (rank.get(m.NAME, len(ORDER)), m.NAME))
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="liplab",
        description=("Corrective 3D reconstruction of lips from monocular video "
                     "(Garrido et al., SIGGRAPH Asia 2016). Units are centimetres throughout."),
        epilog="Run `liplab <command> --help` for the options of one stage.",
    )
    parser.add_argument("--version", action="version", version=f"liplab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    sub.required = True
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    code = _main(argv)
    if code == 130 and argv is None:
        # The program itself (not a call from Python): the interrupt may have stopped a library in the
        # middle of its import, and its exit handlers can then fail and turn exit status 130 into 1.
        # Everything of ours is cleaned up already: flush and leave without them.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    return code


def _main(argv: list[str] | None) -> int:
    import signal

    parser = build_parser()
    args = parser.parse_args(argv)
    # Ctrl-C and kill (SIGTERM) unwind alike: temporary files and staging folders are removed on the way out
    reset_interrupt()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            if signal.getsignal(sig) is not signal.SIG_IGN:  # a background job ignores SIGINT: keep that
                old[sig] = signal.signal(sig, request_interrupt)
        except ValueError:  # not the main thread (embedded use): leave signals alone
            pass
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return _interrupted()
    except LiplabError as err:
        if interrupted():  # an error the interrupt caused
            return _interrupted()
        print(f"liplab: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the file system refused (permissions, space, read-only): the user can act
        if interrupted():
            return _interrupted()
        where = f" ({err.filename})" if err.filename else ""
        reason = err.strerror or " ".join(str(err).split()) or type(err).__name__
        print(f"liplab: error: {reason}{where}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - the user gets one line, developers get LIPLAB_DEBUG
        if interrupted():  # the signal surfaced as another exception inside a library
            return _interrupted()
        if os.environ.get("LIPLAB_DEBUG"):
            raise
        msg = " ".join(str(err).split()) or type(err).__name__
        print(f"liplab: internal error: {type(err).__name__}: {msg} (set LIPLAB_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return 3
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _interrupted() -> int:
    print("liplab: interrupted; nothing was left half-written", file=sys.stderr)
    return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
