"""``icdc benchmark <sub-verb>``: ``relative`` (trajectory bags), ``pairs`` (SuperGlue pairs file);
further sub-verbs (``absolute``) plug in by adding a module to ``SUBVERBS`` exposing
``add_arguments(parser)`` and ``run(args) -> int``."""
from __future__ import annotations

import argparse
import importlib

SUBVERBS = {
    "relative": ("icdc_ros.benchmark.relative", "relative pose on trajectory bags (paper Tables II-III)"),
    "pairs": ("icdc_ros.benchmark.pairs_file", "relative pose on a SuperGlue/LoFTR pairs file"),
    "absolute": ("icdc_ros.benchmark.absolute", "absolute pose (localization) on trajectory bags"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", required=True, metavar="{" + ",".join(SUBVERBS) + "}")
    for name, (module, help_) in SUBVERBS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue  # not installed yet
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or "").strip().split("\n\n")[0])
        mod.add_arguments(p)
        p.set_defaults(_benchmark_run=mod.run)


def run(args: argparse.Namespace) -> int:
    return args._benchmark_run(args)
