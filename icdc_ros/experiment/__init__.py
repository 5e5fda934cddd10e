"""``icdc experiment``: the paper's experiment (§IV, Tables II–V) on a set of places.

    icdc experiment --bags DIR --out RUN_DIR [--methods M...] [--seeds N] [--test-place P] [--r2d2-weights W]

Split as the paper: train on every place but one, test on the held-out place (its trajectories are
never seen in training). Stages, each cached under RUN_DIR (``--resume`` continues a run; a stage whose
output exists is skipped):

1. ``maps/<place>``: ``icdc refine-map`` of each training place (the sparse-map source needs its points);
2. NeRF blocks per training trajectory: taken from ``--nerf ROOT`` (``ROOT/<place>/<traj>/blocks.json``,
   provenance-checked against the bags when rendering; the committed sample has ``bags/nerf/``), else
   trained into ``nerf/<place>`` with ``--nerf-minutes``;
3. ``depth/``: NeRF depth of every training frame at ``--render-scale`` (docs/design.md §5 files);
4. ``data/<source>/<place>``: correspondence datasets — ``homography`` (R2D2's and SiLK's own
   self-supervision), ``sparse`` (the refined map's points), ``icdc`` (NeRF depth, loop + depth tests),
   ``oracle`` (the synthetic ground-truth depth);
5. ``train/<method>/seed<k>``: R2D2 fine-tuned from the official weights (as the paper), SiLK from scratch
   (no SiLK weights offline);
6. ``bench/<method>/seed<k>/{relative,absolute}``: the relative and absolute benchmark on the test place;
7. ``report.json`` / ``report.md`` / ``cdf.png`` / ``methods.png`` (+ a correspondence and a depth picture):
   mean ± spread over seeds, and the gap reduction at AUC@20° as the paper computes it:
   (cross_trained − cross_default) / (intra_default − cross_default), per family against its own default
   (R2D2 against the official weights; SiLK, which has no default weights here, against ``silk_homography``).

The seed of a run varies the training (pair order, crops, augmentation) and the robust estimators; the
default weights' spread is the estimators' alone. SuperPoint, the paper's lower bound, has no weights
offline and is listed as unavailable.

Modules: ``config`` (the methods and ExperimentConfig), ``orchestrate`` (the stages and the run), ``jobs``
(``--jobs N``: the methods split over worker processes),
``report`` (summaries, tables, report.json / report.md), ``plots`` (figures), ``cli`` (the verb).
"""
from icdc_ros.experiment.cli import add_arguments, run
from icdc_ros.experiment.config import DEFAULT_METHODS, FAMILY_DEFAULT, METHODS, UNAVAILABLE, ExperimentConfig, Method
from icdc_ros.experiment.orchestrate import Experiment, evaluate_method, has_truth, places_of
from icdc_ros.experiment.plots import plot_dataset_pair, plot_run_cdf
from icdc_ros.experiment.report import (assign_gap_reductions, gap_reduction, mean_spread, methods_tables,
                                        report_markdown, summarize_absolute, summarize_relative, write_report,
                                        write_report_files)

__all__ = ["METHODS", "DEFAULT_METHODS", "Method", "FAMILY_DEFAULT", "UNAVAILABLE", "ExperimentConfig", "Experiment", "evaluate_method",
           "places_of", "has_truth", "gap_reduction", "assign_gap_reductions", "methods_tables", "mean_spread",
           "summarize_relative", "summarize_absolute", "report_markdown", "write_report", "write_report_files",
           "plot_dataset_pair", "plot_run_cdf", "run", "add_arguments"]
