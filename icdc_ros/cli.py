"""The ``icdc`` command line: one verb per pipeline stage (docs/design.md §8).

Each verb lives in its stage's module, which exposes ``add_arguments(parser)`` and
``run(args) -> int``; this file only maps verb names to modules and imports them lazily, so
``icdc --help`` is fast and a verb's heavy dependencies load only when it runs.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from icdc_ros.utils import InputError, logger, setup_logging

# verb -> (module, one-line help). Keep in the order of docs/design.md §8.
VERBS: dict[str, tuple[str, str]] = {
    "synth": ("icdc_ros.data.synth", "generate synthetic multi-place street scenes (4Seasons layout + bags)"),
    "import-4seasons": ("icdc_ros.data.importer", "import one 4Seasons recording into a rosbag2 MCAP bag"),
    "play": ("icdc_ros.nodes.bag_player", "replay bags as ROS 2 topics in-process (bag_player node)"),
    "refine-map": ("icdc_ros.sfm.refine", "refine the joint map of a place (and per-pair maps) from bags"),
    "train-nerf": ("icdc_ros.nerf.train", "train per-domain block NeRFs with sparse depth supervision"),
    "render-depth": ("icdc_ros.nerf.render", "render z-depth from block NeRFs into docs/design.md §5 depth files"),
    "eval-depth": ("icdc_ros.evaluation.nerf_depth", "depth-quality report of block NeRFs on held-out frames"),
    "correspondences": ("icdc_ros.correspondence.generate", "build a correspondence dataset from a depth source"),
    "extract": ("icdc_ros.features.extract", "extract local features into an hloc-layout features.h5"),
    "train-extractor": ("icdc_ros.features.train", "train an extractor (R2D2, SiLK) on correspondence datasets"),
    "localize": ("icdc_ros.localization.localize", "localize a query bag against a prior map"),
    "benchmark": ("icdc_ros.benchmark.cli", "relative-pose, absolute-pose and pairs-file benchmarks"),
    "experiment": ("icdc_ros.experiment", "the paper's experiment: every method, train on two places, test on the third"),
}


def available_verbs() -> dict[str, tuple[str, str]]:
    """The verbs whose module is part of this installation (checked without importing it)."""
    import importlib.util

    out = {}
    for verb, (module, help_) in VERBS.items():
        try:
            if importlib.util.find_spec(module) is not None:
                out[verb] = (module, help_)
        except ModuleNotFoundError:
            pass
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="icdc", description="iCDC: implicit cross-domain correspondences — one verb per pipeline stage.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module, help_) in available_verbs().items():
        p = sub.add_parser(verb, help=help_, description=help_)
        p.set_defaults(_module=module)
        p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
        # Arguments are added lazily (below) so that only the chosen verb's module is imported.
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    verb = next((a for a in argv if not a.startswith("-")), None)
    if verb in available_verbs():
        # Re-parse with the chosen verb's own arguments.
        sub_action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        module = importlib.import_module(VERBS[verb][0])
        module.add_arguments(sub_action.choices[verb])
    args = parser.parse_args(argv)
    setup_logging(logging.DEBUG if getattr(args, "verbose", False) else logging.INFO)
    if args.verb is None:
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except InputError as exc:
        logger.error("%s", one_line(str(exc)))
        return 2
    except OSError as exc:  # a file the verb was pointed at cannot be opened: the user's input, not a bug
        if exc.filename is None:
            raise
        logger.error("%s: %s", exc.filename, one_line(exc.strerror or str(exc)))
        return 2


def one_line(text: str) -> str:
    """A message on one line (the CLI reports bad input in one line, never a traceback)."""
    return " ".join(line.strip() for line in str(text).splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
