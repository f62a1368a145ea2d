"""Command-line interface: `ovaf COMMAND` / `python app.py COMMAND`. No command opens the GUI.

Each subcommand lives in `ovaf_app/commands/<name>.py` with `add_arguments(parser)` and `run(args) -> int`.
User errors (OvafError) print one line on stderr and exit 2; tracebacks only with --debug.
"""
from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

COMMANDS = {
    "ingest": "read an RGB-D capture (or make a synthetic one) into a scene folder",
    "label": "run perception on a scene: per-frame affordance labels and embeddings",
    "train": "train the affordance field of a scene",
    "query": "answer instructions: highlighted regions and grasp targets",
    "render": "render a scene (and a query's answer) to PNG headlessly (EGL)",
    "gui": "open the Open3D app with a query box",
    "eval": "evaluate a field against a scene's ground truth, or run the benchmark",
    "bench": "measure speed and memory on this machine",
    "demo": "build, train, query, evaluate and render the sample scene headlessly",
    "batch": "ingest, train and evaluate many captures (locally or on a Ray cluster)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ovaf", description="Open-vocabulary affordance fields for RGB-D scenes.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="CPU threads for torch (default: all cores; 1 is faster on a busy shared machine)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        importlib.import_module(f"ovaf_app.commands.{name}").add_arguments(p)
    return parser


def _command_words(argv: list[str]) -> list[str]:
    """argv without the global options (--debug, --threads N): empty means "open the GUI"."""
    words, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--threads":
            skip = True
        elif a != "--debug" and not a.startswith("--threads="):
            words.append(a)
    return words


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from .interrupts import install_signal_handlers, remove_staged

    restore = install_signal_handlers()  # first: a signal while modules load is one line too
    try:
        return _main(argv, remove_staged)
    except KeyboardInterrupt as exc:  # before a command ran (parsing, imports)
        print(f"ovaf: interrupted ({signal.Signals(getattr(exc, 'signum', 2)).name})", file=sys.stderr)
        return 128 + getattr(exc, "signum", 2)
    finally:
        restore()


def _main(argv: list[str], remove_staged) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    parser = build_parser()
    if not _command_words(argv):
        argv = [*argv, "gui"]
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.debug:
        os.environ["OVAF_DEBUG"] = "1"  # native chatter (the renderer's banner) is shown too
    if args.threads is not None:
        if args.threads < 1:
            print("ovaf: error: --threads must be >= 1", file=sys.stderr)
            return 2
        import torch

        torch.set_num_threads(args.threads)
    from .errors import OvafError

    ok = False
    try:
        code = int(importlib.import_module(f"ovaf_app.commands.{args.command}").run(args) or 0)
        ok = code == 0
        return code
    except OvafError as exc:
        if args.debug:
            raise
        print(f"ovaf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # SIGINT, SIGTERM or SIGHUP (interrupts.Interrupted): outputs left untouched
        signum = getattr(exc, "signum", 2)
        print(f"ovaf {args.command}: interrupted ({signal.Signals(signum).name})",
              file=sys.stderr)
        return 128 + signum
    except OSError as exc:  # the machine refused a file (permissions, a full disk, a vanished folder): name it
        if args.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"ovaf {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, not bad input: still one line unless --debug
        if args.debug:
            raise
        print(f"ovaf {args.command}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)", file=sys.stderr)
        return 1
    finally:
        if not ok:
            remove_staged()
