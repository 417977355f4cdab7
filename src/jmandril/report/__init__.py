"""Tables, plots and pages from results (`evaluate.evaluate_runs`): SpriteWorld's EVD
against demonstrations (the paper's Figs. 4, 5, 7) and Houses' success rates in Table 5's
layout.

  results   reading and validating results files; split and metric names
  tables    SpriteWorld's tables, picks, bars and the headline layout
  houses    Houses' tables (Table 5's layout), JSON and CSV
  plots     every figure
  page      the results pages of both families
"""

from jmandril.report.houses import (
    HOUSES_IRL,
    HOUSES_JSON_NAMES,
    HOUSES_NAMES,
    houses_csv,
    houses_curves,
    houses_diff,
    houses_json,
    houses_markdown,
    houses_paired,
    houses_picked,
    houses_table,
    houses_versus,
    mean_curve,
)
from jmandril.report.page import (
    PLOTS,
    measured_text,
    read_headline,
    write_houses_page,
    write_page,
)
from jmandril.report.plots import (
    plot,
    plot_houses,
    plot_houses_curves,
    plot_houses_training,
    plot_rewards,
    plot_training,
)
from jmandril.report.results import (
    GROUPS,
    HOUSES_SPLITS,
    ORDER,
    TEST_SPLITS,
    load_results,
    read_results,
)
from jmandril.report.tables import (
    HEADLINE_METHODS,
    LABELS,
    LEGEND,
    PICKS_LEGEND,
    REF_LABELS,
    REFERENCES,
    bars,
    conditional_check,
    d_tr_rule,
    footer,
    headline,
    headline_mandril,
    mandril_forms,
    meta_val_score,
    paired_table,
    per_task,
    picks,
    plateau_check,
    table,
    tails,
    tuning_table,
    versus,
)

__all__ = [
    "GROUPS", "HEADLINE_METHODS", "HOUSES_IRL", "HOUSES_JSON_NAMES", "HOUSES_NAMES",
    "HOUSES_SPLITS", "LABELS", "LEGEND", "ORDER", "PICKS_LEGEND", "PLOTS", "REFERENCES",
    "REF_LABELS", "TEST_SPLITS", "bars", "conditional_check", "d_tr_rule", "footer",
    "headline", "headline_mandril", "houses_csv", "houses_curves", "houses_diff",
    "houses_json", "houses_markdown", "houses_paired", "houses_picked", "houses_table",
    "houses_versus", "load_results", "mandril_forms", "mean_curve", "measured_text",
    "meta_val_score", "paired_table", "per_task", "picks", "plateau_check", "plot",
    "plot_houses", "plot_houses_curves", "plot_houses_training", "plot_rewards",
    "plot_training", "read_headline", "read_results", "table", "tails", "tuning_table",
    "versus", "write_houses_page", "write_page",
]
