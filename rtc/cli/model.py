"""``rtc model build``: build (or rebuild) the optical model of a conf and cache it."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def _build(args: argparse.Namespace) -> int:
    """rtc.optics.cli's build (one home): the model, and the band model for the band camera or --band."""
    from rtc.optics.cli import main

    argv = ["build"] + (["--conf", args.conf] if args.conf else []) + (["--band"] if args.band else []) \
        + (["--force"] if args.force else [])
    return main(argv)


def _show(args: argparse.Namespace) -> int:
    from rtc import config, optics

    conf = config.load(args.conf)
    model = optics.load_model(conf)
    print(f"{model}\ncache {optics.cache_path(conf)}\ncoupling efficiency (flat) {model.coupling_efficiency:.4f}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc model build|show``."""
    p = sub.add_parser("model", help="build or show the optical model of a conf")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION")
    b = msub.add_parser("build", help="build the model with hcipy and cache it")
    b.add_argument("--conf", default=None)
    b.add_argument("--band", action="store_true", help="also build the band model (always when optics.camera is band)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cache is up to date")
    b.set_defaults(func=_build)
    s = msub.add_parser("show", help="load the cached model and describe it")
    s.add_argument("--conf", default=None)
    s.set_defaults(func=_show)
