"""Tables from episode records: the paper's Table 2 shape (methods as rows; per viewpoint the
settings and their average as columns), success with Wilson 95 % intervals, as markdown, JSON
and a bar plot; and the cue-swap table (how often the cued bag B vs the named bag A).

"Average" pools a method's episodes over the settings shown (with 24 episodes per setting this
is the mean of the three rates, the paper's average), with its own Wilson interval.

:func:`build_report` makes an :class:`EvalReport` from the records; :func:`write_report` renders
it (``table.md``, ``results.json`` from :meth:`EvalReport.to_json`, ``success.png``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from cueflow_rt.eval.episode import EpisodeRecord, EvalTest
from cueflow_rt.eval.stats import Rate, wilson
from cueflow_rt.sim.rules import GraspRules

VIEWPOINT_TITLES = {"training": "Tabletop (training viewpoint)", "mobile_base": "Mobile base"}
AVERAGE = "Average"

# table[viewpoint][method][column] -> Rate
Table = dict[str, dict[str, dict[str, Rate]]]
# What counts as a hit: the judged bag delivered ("success"); in the cue-swap test the same
# ("cue_followed": the cued bag B) or the named bag A grasped first ("language_followed").
Judgement = Literal["success", "cue_followed", "language_followed"]
# method -> "viewpoint/setting" -> outcome (or "refused") -> count
OutcomeCounts = dict[str, dict[str, dict[str, int]]]
# A rate as results.json writes it: successes, trials, rate (null without trials), low, high.
RateJson = dict[str, int | float | None]


def _ordered(values: list[str], order: list[str]) -> list[str]:
    seen = [v for v in order if v in values]
    return seen + sorted(set(values) - set(seen))


def success_table(records: Sequence[EpisodeRecord], judged: Judgement = "success") -> Table:
    """Rates of the ``judged`` hit per viewpoint, method and setting, plus the average column.
    Methods keep their first-seen order."""
    methods: list[str] = []
    viewpoints: list[str] = []
    cells: dict[tuple[str, str, str], list[bool]] = {}
    for r in records:
        vp, setting, method = r.episode.viewpoint, r.episode.setting, r.method
        if method not in methods:
            methods.append(method)
        if vp not in viewpoints:
            viewpoints.append(vp)
        cells.setdefault((vp, method, setting), []).append(_hit(r, judged))
    table: Table = {}
    for vp in _ordered(viewpoints, list(VIEWPOINT_TITLES)):
        settings = _ordered(sorted({s for (v, _, s) in cells if v == vp}), ["I", "II", "III"])
        table[vp] = {}
        for method in methods:
            row: dict[str, Rate] = {}
            pooled: list[bool] = []
            for s in settings:
                hits = cells.get((vp, method, s), [])
                row[s] = wilson(sum(hits), len(hits))
                pooled += hits
            row[AVERAGE] = wilson(sum(pooled), len(pooled))
            table[vp][method] = row
    return table


def _hit(record: EpisodeRecord, judged: Judgement) -> bool:
    if judged == "language_followed":  # the named bag A picked first
        return record.first_grasp == record.episode.target
    # "cue_followed": the cued bag B delivered, the judged target of the cue swap
    return record.success


def _cell(rate: Rate) -> str:
    if rate.trials == 0:
        return "-"
    return f"{100 * rate.value:.1f} [{100 * rate.low:.1f}, {100 * rate.high:.1f}]"


def markdown(table: Table, title: str = "success rate (%)") -> str:
    """One table, methods as rows; per viewpoint its settings and the average (the paper's
    Table 2 halves side by side). Cells: rate [Wilson 95 % interval]; n in the header."""
    viewpoints = list(table)
    columns = [(vp, c) for vp in viewpoints for c in next(iter(table[vp].values()))]
    header = ["method"] + [
        f"{VIEWPOINT_TITLES.get(vp, vp)}: {'setting ' + c if c != AVERAGE else c}"
        for vp, c in columns
    ]
    methods = list(next(iter(table.values())))
    lines = [
        f"{title}, Wilson 95 % intervals",
        "",
        "| " + " | ".join(header) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for m in methods:
        cells = [_cell(table[vp][m][c]) for vp, c in columns]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    trials = sorted({table[vp][m][c].trials for vp, c in columns if c != AVERAGE for m in methods})
    lines += ["", f"episodes per cell: {', '.join(map(str, trials))}"]
    return "\n".join(lines)


def rate_json(r: Rate) -> RateJson:
    return {
        "successes": r.successes,
        "trials": r.trials,
        "rate": None if r.trials == 0 else r.value,
        "low": r.low,
        "high": r.high,
    }


def table_json(table: Table) -> dict[str, dict[str, dict[str, RateJson]]]:
    return {
        vp: {
            method: {column: rate_json(r) for column, r in row.items()}
            for method, row in per.items()
        }
        for vp, per in table.items()
    }


def bar_plot(table: Table, path: Path, title: str) -> None:
    """One panel per viewpoint, settings (and the average) on the x axis, a bar per method with
    its Wilson interval."""
    import matplotlib  # here, not at the top: only the plot needs it (and it is slow to load)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    viewpoints = list(table)
    fig, axes = plt.subplots(
        1, len(viewpoints), figsize=(6.4 * len(viewpoints), 3.8), squeeze=False
    )
    for ax, vp in zip(axes[0], viewpoints, strict=True):
        per = table[vp]
        columns = list(next(iter(per.values())))
        width = 0.8 / max(1, len(per))
        for i, (method, row) in enumerate(per.items()):
            x = np.arange(len(columns)) + i * width
            values = [100 * row[c].value if row[c].trials else 0.0 for c in columns]
            errors = [
                [
                    100 * max(0.0, row[c].value - row[c].low) if row[c].trials else 0
                    for c in columns
                ],
                [
                    100 * max(0.0, row[c].high - row[c].value) if row[c].trials else 0
                    for c in columns
                ],
            ]
            ax.bar(x, values, width, yerr=errors, capsize=3, label=method)
        ax.set_xticks(
            np.arange(len(columns)) + width * (len(per) - 1) / 2,
            [c if c == AVERAGE else f"setting {c}" for c in columns],
        )
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 105)
        ax.set_title(VIEWPOINT_TITLES.get(vp, vp))
        ax.legend(fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def outcome_counts(records: Sequence[EpisodeRecord]) -> OutcomeCounts:
    """method -> "viewpoint/setting" -> outcome (or "refused") -> count: what the failures were."""
    out: OutcomeCounts = {}
    for r in records:
        outcome = r.outcome or "refused"
        per = out.setdefault(r.method, {}).setdefault(r.episode.cell, {})
        per[outcome] = per.get(outcome, 0) + 1
    return out


def _median(values: Sequence[float | None]) -> float | None:
    finite = sorted(v for v in values if v is not None)
    if not finite:
        return None
    mid = len(finite) // 2
    return finite[mid] if len(finite) % 2 else 0.5 * (finite[mid - 1] + finite[mid])


def _median_cm(values: Sequence[float | None]) -> str:
    median = _median(values)
    return "-" if median is None else f"{100 * median:.1f}"


def _by_cell(records: Sequence[EpisodeRecord]) -> dict[tuple[str, str], list[EpisodeRecord]]:
    """Records grouped by (method, "viewpoint/setting"), in first-seen order."""
    cells: dict[tuple[str, str], list[EpisodeRecord]] = {}
    for r in records:
        cells.setdefault((r.method, r.episode.cell), []).append(r)
    return cells


def reach_table(records: Sequence[EpisodeRecord]) -> str:
    """Median closest approach of the TCP to the instructed bag's grasp point and to the
    nearest other bag's, per method and cell (cm): success alone cannot tell a near miss from
    a reach to the wrong bag or to the space between two bags."""
    lines = [
        "median closest approach (cm): instructed bag / nearest other bag",
        "",
        "| method | cell | episodes | instructed bag | other bag |",
        "|---|---|---:|---:|---:|",
    ]
    for (method, cell), rs in _by_cell(records).items():
        named = _median_cm([r.closest_approach_m for r in rs])
        other = _median_cm([r.closest_other_m for r in rs])
        lines.append(f"| {method} | {cell} | {len(rs)} | {named} | {other} |")
    return "\n".join(lines)


def close_table(records: Sequence[EpisodeRecord]) -> str:
    """Where the gripper first closed with nothing held, against the instructed handle, per
    method and cell: medians of the distance, the jaws' angle to the handle's thin side and the
    height above it, and how many of those closes were inside both grasp limits (3 cm, 35 deg;
    such a close grasps the instructed bag). A near miss at the close reads here."""
    rules = GraspRules()
    lines = [
        "first close with nothing held, against the instructed handle (medians)",
        "",
        "| method | cell | episodes | closed | distance cm | jaw deg | height cm | inside 3 cm and 35 deg "
        "| missed, then closed again | missed, then grasped |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for (method, cell), rs in _by_cell(records).items():
        closes = [r.first_close for r in rs if r.first_close is not None]
        inside = sum(
            c.distance_m <= rules.grasp_radius_m and c.jaw_deg <= rules.jaw_alignment_deg
            for c in closes
        )
        jaw = _median([c.jaw_deg for c in closes])
        lines.append(
            f"| {method} | {cell} | {len(rs)} | {len(closes)} "
            f"| {_median_cm([c.distance_m for c in closes])} | {'-' if jaw is None else f'{jaw:.0f}'} "
            f"| {_median_cm([c.height_m for c in closes])} | {inside} | {_retries(rs)} |"
        )  # fmt: skip
    return "\n".join(lines)


def _retries(records: Sequence[EpisodeRecord]) -> str:
    """The close table's last two cells: episodes whose gripper closed on nothing and then
    closed again, and those that grasped a bag after such a miss ("-" where the records
    predate ``missed_closes``)."""
    counted = [(r.missed_closes, r.first_grasp) for r in records if r.missed_closes is not None]
    if len(counted) < len(records):
        return "- | -"
    again = sum(missed >= 2 for missed, _ in counted)
    grasped = sum(missed >= 1 and grasp is not None for missed, grasp in counted)
    return f"{again} | {grasped}"


@dataclass(frozen=True)
class JudgedTable:
    """One success table of a report: what it judges (its results.json key) and its title."""

    judged: Judgement
    title: str
    table: Table


@dataclass(frozen=True)
class EvalReport:
    """A test's results: its tables (the first is plotted), what the failures were, and every
    episode record."""

    test: EvalTest
    tables: tuple[JudgedTable, ...]
    plot_title: str
    outcomes: OutcomeCounts
    episodes: tuple[EpisodeRecord, ...]

    def markdown(self) -> str:
        """table.md: the tables; after a success table, the closest approaches (the cue swap
        judges bags, not reaches)."""
        parts = [markdown(t.table, t.title) for t in self.tables]
        if self.test is not EvalTest.CUE_SWAP:
            parts.append(reach_table(self.episodes))
            if any(r.first_close is not None for r in self.episodes):
                parts.append(close_table(self.episodes))
        return "\n\n".join(parts)

    def to_json(self) -> dict[str, object]:
        """results.json: the test, a table per judgement, the outcome counts, the records."""
        out: dict[str, object] = {"test": self.test.value}
        out |= {t.judged: table_json(t.table) for t in self.tables}
        out["outcomes"] = self.outcomes
        out["episodes"] = [r.to_json() for r in self.episodes]
        return out


def build_report(records: Sequence[EpisodeRecord], test: EvalTest) -> EvalReport:
    tables: tuple[JudgedTable, ...]
    if test is EvalTest.CUE_SWAP:
        tables = (
            _judged(records, "cue_followed", "cue swap: the cued bag B delivered (%)"),
            _judged(records, "language_followed", "cue swap: the named bag A grasped first (%)"),
        )
        plot_title = "cue swap: cued bag delivered, Wilson 95 %"
    else:
        label = "reactivity (target moved after grounding): " if test is EvalTest.REACTIVITY else ""
        tables = (_judged(records, "success", f"{label}success rate (%)"),)
        plot_title = f"{label}success rate, Wilson 95 %"
    return EvalReport(test, tables, plot_title, outcome_counts(records), tuple(records))


def _judged(records: Sequence[EpisodeRecord], judged: Judgement, title: str) -> JudgedTable:
    return JudgedTable(judged, title, success_table(records, judged))


def write_report(report: EvalReport, out_dir: Path) -> str:
    """table.md, results.json and success.png for a test's report; returns the markdown."""
    out_dir.mkdir(parents=True, exist_ok=True)
    text = report.markdown()
    (out_dir / "table.md").write_text(text + "\n")
    (out_dir / "results.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    bar_plot(report.tables[0].table, out_dir / "success.png", report.plot_title)
    return text
