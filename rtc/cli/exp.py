"""``rtc exp NAME --conf FILE [options]``: run one of the paper's experiments on a running loop.

The experiments are a table, ``name -> ("module:function", one-line help)``; adding one is one
row. The function is the experiment's ``main(argv) -> int``, which parses its own options
(``rtc exp NAME --help`` shows them) and writes its numbers (JSON) and figure (PNG) under
``{run_dir}/exp/NAME/``. Only the module of the experiment being run is imported.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["register", "EXPERIMENTS"]

EXPERIMENTS: dict[str, tuple[str, str]] = {
    "latency": ("rtc.exp.latency:main", "DM poke to WFS response, in frames and ms (the paper: 2.7 ms)"),
    "static": ("rtc.exp.static:main", "correction vs injected static Zernike, stable range, cross-talk (Fig. 2)"),
    "flux": ("rtc.exp.flux:main", "closed-loop residual and noise vs photon flux, limiting magnitude (model chain)"),
    "alignment": ("rtc.exp.alignment:main", "range, correction, sensed modes vs lantern offset and defocus (model chain)"),
    "band": ("rtc.exp.band:main", "broadband light and spectral dispersion: range, sensed modes, more modes than ports"),
    "lantern": ("rtc.exp.lantern:main", "realistic 19-core taper vs the ideal unitary: loss, sensed modes, correction, "
                                        "cross-talk (model chain)"),
    "lwe": ("rtc.exp.lwe:main", "LWE degrees of freedom sensed, segment-piston correction (Fig. 4; conf/lwe.yaml)"),
    "dynamic": ("rtc.exp.dynamic:main", "rejection transfer function under AR(1) vs the model (Fig. 3; conf/dynamic.yaml)"),
    "control": ("rtc.exp.control:main", "integrator (best gain), LQG, predictor vs their models and the min-variance bound"),
    "firststage": ("rtc.exp.firststage:main", "the PLWFS behind a first-stage AO loop: low-order residual, Strehl, "
                   "aliasing floor vs an ideal sensor (model chain)"),
    "stability": ("rtc.exp.stability:main", "closed-loop selfRM err after a lantern drift vs the model (conf/stability.yaml)"),
}


def _runner(target: str):
    module, _, func = target.partition(":")

    def run(args: argparse.Namespace) -> int:
        return int(getattr(importlib.import_module(module), func)(list(args.exp_args)) or 0)

    return run


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc exp NAME ...``, one sub-command per row of `EXPERIMENTS`."""
    p = sub.add_parser("exp", help="run an experiment of the paper on the running loop (JSON + PNG)",
                       description=__doc__.splitlines()[0])
    esub = p.add_subparsers(dest="experiment", metavar="NAME", parser_class=argparse.ArgumentParser)
    for name, (target, help_) in EXPERIMENTS.items():
        # every argument, --help included, goes to the experiment's own parser: this one knows no options
        e = esub.add_parser(name, help=help_, add_help=False, prefix_chars="\0")
        e.add_argument("exp_args", nargs="*")
        e.set_defaults(func=_runner(target))
