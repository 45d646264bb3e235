"""The batch report: Tables 5-8 beside the paper's, FOPID/IOPID ratios, the verdicts, Figs. 10-16.

`write_report(out_dir)` reads what `deltasim.batch` left in a folder (``results.csv``,
``batch.json`` and the runs' MCAP logs) and writes ``report.md`` and ``figures/*.png``. It needs
nothing from the batch process itself, so a report can be regenerated from a folder at any time.

Layout (the paper's): per condition, one table with rows index × signal and, for T1, T2, T3,
the columns FOPID ours | paper, IOPID ours | paper; then a table of the FOPID/IOPID ratio here
and in the paper. Per condition four figures, each with one panel column per trajectory
overlaying FOPID and IOPID as the paper does: 3D tracking (Figs. 10, 14, 15, 16), spatial error
(Fig. 11), joint error (Fig. 12) and joint torque (Fig. 13); the paper shows the last three only
for the nominal test, we draw them for all four.

"FOPID beats IOPID" on an index means a smaller value, for every index, including the RMS torque
(less effort); the verdicts count the (trajectory, signal) entries where FOPID's value is below
IOPID's, here and in the paper.

References
----------
Angel & Viola (2018), Tables 5-8, Figs. 10-16.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from deltasim.batch import BATCH_LOCK, FIGURE_KINDS, FIGURES_DIR, REPORT_FILE, RESULTS_FILE, mark_reported, read_manifest, read_results_csv
from deltasim.errors import ConfigError, user_file
from deltasim.executors import Executor, SerialExecutor
from deltasim.metrics import INDEX_UNITS, INDEXES, load_paper_results
from deltasim.names import Condition, Controller
from deltasim.outputs import OutputLock, inside, save_figure, write_text

__all__ = [
    "FIGURE_KINDS",
    "TABLE_NUMBERS",
    "Verdict",
    "build_report",
    "render_failures",
    "render_figures",
    "render_headline",
    "render_summary",
    "render_tables",
    "verdicts",
    "write_figures",
    "write_report",
]


TABLE_NUMBERS = {Condition.NOMINAL.value: 5, Condition.DISTURBANCE.value: 6, Condition.PAYLOAD.value: 7, Condition.NOISE.value: 8}
CONDITION_TITLES = {
    Condition.NOMINAL.value: "nominal operating conditions",
    Condition.DISTURBANCE.value: "external disturbance in the applied torque (eq. 47)",
    Condition.PAYLOAD.value: "critical payload at the mobile platform",
    Condition.NOISE.value: "random noise in the feedback loop",
}
FIGURE_TITLES = {"tracking": "tracking", "spatial_error": "spatial error", "joint_error": "joint error", "torque": "applied torque"}
_PAPER_FIGURES = {
    (Condition.NOMINAL.value, "tracking"): 10, (Condition.NOMINAL.value, "spatial_error"): 11,
    (Condition.NOMINAL.value, "joint_error"): 12, (Condition.NOMINAL.value, "torque"): 13,
    (Condition.DISTURBANCE.value, "tracking"): 14, (Condition.PAYLOAD.value, "tracking"): 15,
    (Condition.NOISE.value, "tracking"): 16,
}
INDEX_LABELS = {
    "rmse_position": "RMSE position error",
    "rmse_joint": "RMSE joint error",
    "rms_torque": "RMS applied torque",
    "tracking_norm": "Individual tracking norm N",
    "global_tracking_norm": "Global tracking norm N_total",
}
SIGNAL_LABELS = {"x": "X", "y": "Y", "z": "Z", "alpha1": "α1", "alpha2": "α2", "alpha3": "α3", "all": "all joints"}
_CONTROLLER_LABELS = {c.value: c.value.upper() for c in Controller}
_COLORS = {Controller.FOPID.value: "C0", Controller.IOPID.value: "C3"}
_LINESTYLES = {Controller.FOPID.value: "-", Controller.IOPID.value: "-."}
"""FOPID solid blue, IOPID dash-dotted red: told apart by line style as well as colour (and in grey)."""
LEGEND_FONT_SIZE = 10

Results = Mapping[tuple[str, str, str, str, str], float]
Paper = Mapping[tuple[str, str, str, str], tuple[float, float]]


# -- numbers -------------------------------------------------------------------------------------
def _fmt(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.4g}" if abs(value) < 1000 else f"{value:.0f}"


def _fmt_ratio(value: float | None) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.3f}"


def _ratio(fopid: float | None, iopid: float | None) -> float | None:
    if fopid is None or iopid is None or iopid == 0:
        return None
    return fopid / iopid


def _conditions(results: Results) -> list[str]:
    present = {k[0] for k in results}
    return [c for c in Condition.values() if c in present]


def _trajectories(results: Results, condition: str | None = None) -> list[str]:
    return sorted({k[1] for k in results if condition is None or k[0] == condition})


def _signals() -> list[tuple[str, str]]:
    return [(index, signal) for index, signals in INDEXES.items() for signal in signals]


TIE_TOLERANCE = 0.01
"""Relative difference below which FOPID and IOPID count as tied (the paper prints 3-4 digits)."""


def _compare(fopid: float, iopid: float, tolerance: float = TIE_TOLERANCE) -> int:
    """-1 FOPID lower, 0 tie (within `tolerance` of IOPID), +1 FOPID higher."""
    scale = max(abs(fopid), abs(iopid))
    if scale == 0 or abs(fopid - iopid) <= tolerance * scale:
        return 0
    return -1 if fopid < iopid else 1


@dataclass(frozen=True)
class Tally:
    """How FOPID compares with IOPID over some (trajectory, signal) entries."""

    lower: int = 0
    tie: int = 0
    higher: int = 0

    @property
    def total(self) -> int:
        return self.lower + self.tie + self.higher

    @property
    def word(self) -> str:
        """"yes" (FOPID lower in every entry), "no" (higher in every one), "tie", "mixed" or "n/a"."""
        if self.total == 0:
            return "n/a"
        for count, word in ((self.lower, "yes"), (self.higher, "no"), (self.tie, "tie")):
            if count == self.total:
                return word
        return "mixed"

    def describe(self) -> str:
        if self.total == 0:
            return "n/a"
        if self.word != "mixed":
            return f"{self.word} ({self.total}/{self.total})"
        parts = [f"{n} {label}" for n, label in ((self.lower, "lower"), (self.tie, "tie"), (self.higher, "higher")) if n]
        return "mixed: " + ", ".join(parts)

    def add(self, comparison: int) -> Tally:
        return Tally(self.lower + (comparison < 0), self.tie + (comparison == 0), self.higher + (comparison > 0))


@dataclass(frozen=True)
class Verdict:
    """For one condition and index: does FOPID have the lower value than IOPID, here and in the paper?"""

    condition: str
    index: str
    here: Tally
    paper: Tally

    @property
    def agrees(self) -> bool | None:
        if self.here.total == 0 or self.paper.total == 0:
            return None
        return self.here.word == self.paper.word


def verdicts(results: Results, paper: Paper, tolerance: float = TIE_TOLERANCE) -> list[Verdict]:
    """Does FOPID beat IOPID, per condition and index, here (on the trajectories run) and in the paper?

    Entries within `tolerance` (relative) count as ties. The paper's tally is over the same
    trajectories as ours, so both sides answer the same question.
    """
    out = []
    for condition in _conditions(results):
        trajectories = _trajectories(results, condition)
        for index, signals in INDEXES.items():
            here, there = Tally(), Tally()
            for trajectory in trajectories:
                for signal in signals:
                    f = results.get((condition, trajectory, Controller.FOPID, index, signal))
                    i = results.get((condition, trajectory, Controller.IOPID, index, signal))
                    if f is not None and i is not None:
                        here = here.add(_compare(f, i, tolerance))
                    p = paper.get((condition, trajectory, index, signal))
                    if p is not None:
                        there = there.add(_compare(p[0], p[1], tolerance))
            out.append(Verdict(condition, index, here, there))
    return out


# -- markdown ------------------------------------------------------------------------------------
def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str]) -> str:
    marks = {"l": ":--", "r": "--:", "c": ":-:"}
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(marks[a] for a in align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def render_condition_table(results: Results, paper: Paper, condition: str) -> str:
    """One of Tables 5-8 in the paper's layout, ours beside the paper's, then the FOPID/IOPID ratios."""
    trajectories = _trajectories(results, condition)
    header = ["Performance index", "Signal"]
    for t in trajectories:
        header += [f"{t} FOPID ours", f"{t} FOPID paper", f"{t} IOPID ours", f"{t} IOPID paper"]
    rows = []
    ratio_rows = []
    previous = None
    for index, signal in _signals():
        label = f"{INDEX_LABELS.get(index, index)} [{INDEX_UNITS.get(index, '')}]" if index != previous else ""
        previous = index
        row = [label, SIGNAL_LABELS.get(signal, signal)]
        ratio_row = [label, SIGNAL_LABELS.get(signal, signal)]
        for t in trajectories:
            ours = {c: results.get((condition, t, c, index, signal)) for c in Controller.values()}
            theirs = paper.get((condition, t, index, signal))
            row += [_fmt(ours[Controller.FOPID]), _fmt(theirs[0] if theirs else None),
                    _fmt(ours[Controller.IOPID]), _fmt(theirs[1] if theirs else None)]
            ratio_row += [_fmt_ratio(_ratio(ours[Controller.FOPID], ours[Controller.IOPID])),
                          _fmt_ratio(_ratio(*theirs) if theirs else None)]
        rows.append(row)
        ratio_rows.append(ratio_row)
    main = _md_table(header, rows, "ll" + "r" * (4 * len(trajectories)))
    ratio_header = ["Performance index", "Signal"] + [h for t in trajectories for h in (f"{t} ours", f"{t} paper")]
    ratios = _md_table(ratio_header, ratio_rows, "ll" + "r" * (2 * len(trajectories)))
    return f"{main}\n\nFOPID / IOPID (below 1: FOPID lower):\n\n{ratios}"


def render_tables(results: Results, paper: Paper, heading: str = "##") -> str:
    """Tables 5-8 (those of the conditions present in `results`), each with its ratio table."""
    parts = []
    for condition in _conditions(results):
        number = TABLE_NUMBERS.get(condition)
        title = f"Table {number}" if number else condition
        parts.append(f"{heading} {title} — {CONDITION_TITLES.get(condition, condition)} (`{condition}`)\n\n"
                     + render_condition_table(results, paper, condition))
    return "\n\n".join(parts)


def render_summary(results: Results, paper: Paper) -> str:
    """The FOPID-vs-IOPID verdict table: per condition and index, here and in the paper."""
    vs = verdicts(results, paper)
    header = ["Condition", "Index", "FOPID lower here", "FOPID lower in the paper", "agree?"]
    rows = []
    for v in vs:
        here = v.here.describe() if v.here.total else "n/a (runs missing)"
        there = v.paper.describe()
        agree = {True: "yes", False: "**no**", None: "—"}[v.agrees]
        rows.append([v.condition, INDEX_LABELS.get(v.index, v.index), here, there, agree])
    return _md_table(header, rows, "llllc")


HEADLINE_GROUPS = (
    ("RMSE position", ("rmse_position",)),
    ("RMSE joint", ("rmse_joint",)),
    ("RMS torque", ("rms_torque",)),
    ("tracking norms", ("tracking_norm", "global_tracking_norm")),
)


def _mean_ratio(results: Results, paper: Paper, condition: str, index: str) -> tuple[float | None, float | None]:
    """Mean FOPID/IOPID ratio of an index over trajectories and signals, ours and the paper's (same entries)."""
    ours, theirs = [], []
    for t in _trajectories(results, condition):
        for signal in INDEXES[index]:
            f = results.get((condition, t, Controller.FOPID, index, signal))
            i = results.get((condition, t, Controller.IOPID, index, signal))
            p = paper.get((condition, t, index, signal))
            if f is not None and i:
                ours.append(f / i)
            if p is not None and p[1]:
                theirs.append(p[0] / p[1])
    mean = lambda xs: sum(xs) / len(xs) if xs else None  # noqa: E731
    return mean(ours), mean(theirs)


def render_headline(results: Results, paper: Paper) -> str:
    """One row per condition: does FOPID have the lower value (here / paper), and the mean FOPID/IOPID ratio of the joint error and global norm."""
    by_key = {(v.condition, v.index): v for v in verdicts(results, paper)}
    header = ["Condition"] + [f"{label}: FOPID lower? here / paper" for label, _ in HEADLINE_GROUPS] + [
        "FOPID/IOPID joint RMSE, here / paper", "FOPID/IOPID N_total, here / paper"]
    rows = []
    for condition in _conditions(results):
        row = [condition]
        for _, indexes in HEADLINE_GROUPS:
            here = Tally()
            there = Tally()
            for index in indexes:
                v = by_key.get((condition, index))
                if v is not None:
                    here = Tally(here.lower + v.here.lower, here.tie + v.here.tie, here.higher + v.here.higher)
                    there = Tally(there.lower + v.paper.lower, there.tie + v.paper.tie, there.higher + v.paper.higher)
            row.append(f"{here.word} / {there.word}")
        for index in ("rmse_joint", "global_tracking_norm"):
            ours, theirs = _mean_ratio(results, paper, condition, index)
            row.append(f"{_fmt_ratio(ours)} / {_fmt_ratio(theirs)}")
        rows.append(row)
    return _md_table(header, rows, "l" + "c" * (len(header) - 1))


def render_failures(manifest: Mapping) -> str:
    """The runs that did not complete, with the reason; "none" when all completed."""
    failed = [r for r in manifest.get("runs", []) if r.get("status") != "ok"]
    if not manifest.get("runs"):
        return "No batch manifest (`batch.json`) found: run statuses unknown."
    if not failed:
        return f"None: all {len(manifest['runs'])} runs completed."
    rows = [[f"`{r['run']}`", r["status"], r.get("reason", "").replace("|", "\\|")] for r in failed]
    return (f"{len(failed)} of {len(manifest['runs'])} runs did not complete; their cells read —.\n\n"
            + _md_table(["Run", "Status", "Reason"], rows, "lll"))


def render_figures(conditions: Sequence[str], figure_base: str, available: set[str] | None = None) -> str:
    """Markdown image links of the figures of each condition (`figure_base`: path from the document)."""
    parts = []
    for condition in conditions:
        links = []
        for kind in FIGURE_KINDS:
            name = f"{condition}_{kind}.png"
            if available is not None and name not in available:
                continue
            number = _PAPER_FIGURES.get((condition, kind))
            cf = f" (cf. Fig. {number})" if number else ""
            links.append(f"![{condition} {FIGURE_TITLES[kind]}{cf}]({figure_base}/{name})")
        if links:
            parts.append(f"**{condition}**\n\n" + "\n".join(links))
    return "\n\n".join(parts)


def _settings_line(manifest: Mapping) -> str:
    s = manifest.get("settings", {})
    if not s:
        return ""
    scenarios = "; ".join(f"`{name}`: {text}" for name, text in s.get("scenario_descriptions", {}).items())
    return (f"Seed {s.get('seed')}; gains `{s.get('gains_source')}`; CTC parameters `{s.get('parameters_source')}`; "
            f"FOPID derivative on `{s.get('fopid_derivative')}`; scenarios {scenarios}. "
            f"{len(manifest.get('runs', []))} runs, {manifest.get('wall_time_s')} s wall "
            f"on {s.get('workers')} worker(s) ({s.get('executor')}).")


def build_report(out_dir: str | Path, figure_base: str = FIGURES_DIR, paper: Paper | None = None,
                 title: str | None = None, heading: str = "##") -> str:
    """The report's markdown for a batch folder (figure links relative to the document: `figure_base`)."""
    out = Path(out_dir)
    results = read_results_csv(out / RESULTS_FILE)
    manifest = read_manifest(out)
    paper = load_paper_results() if paper is None else paper
    conditions = [c for c in Condition.values() if c in {r["condition"] for r in manifest.get("runs", [])}] or _conditions(results)
    figure_dir = out / FIGURES_DIR
    available = {p.name for p in figure_dir.glob("*.png")} if figure_dir.is_dir() else set()
    parts = [
        f"# {title or 'Robustness batch: ours beside Angel & Viola (2018), Tables 5-8'}",
        _settings_line(manifest),
        f"{heading} FOPID vs IOPID\n\nFor each condition and index: in how many (trajectory, signal) entries FOPID's value "
        "is below IOPID's (for the RMS torque: less effort), here and in the paper; values within "
        f"{TIE_TOLERANCE:.0%} of each other count as a tie.\n\n" + render_summary(results, paper),
        f"{heading} Runs that did not complete\n\n" + render_failures(manifest),
        render_tables(results, paper, heading=heading),
    ]
    figures = render_figures(conditions, figure_base, available)
    if figures:
        parts.append(f"{heading} Figures (cf. Figs. 10-16)\n\nSolid blue FOPID, dash-dotted red IOPID, dashed black the reference; one column per trajectory.\n\n" + figures)
    return "\n\n".join(p for p in parts if p) + "\n"


# -- figures -------------------------------------------------------------------------------------
PLOT_POINTS = 4000
"""Samples drawn per curve at most (T1's 18 s at 1 kHz is drawn every 5 ms, the authors' planner rate)."""


def _stride(run) -> int:
    return max(1, -(-len(run) // PLOT_POINTS))


@dataclass(frozen=True)
class FigureJob:
    """The figures of one condition: which logs to read and where to write (for an executor)."""

    out_dir: Path
    condition: str
    trajectories: tuple[str, ...]
    logs: tuple[tuple[str, str, str], ...]  # (trajectory, controller, log file name)


def plot_condition(job: FigureJob) -> list[Path]:
    """Write ``figures/<condition>_{tracking,spatial_error,joint_error,torque}.png`` (worker function)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from deltasim.logs.reader import read_run

    runs = {}
    for trajectory, controller, name in job.logs:  # read whole (the log is the record), drawn decimated
        runs[(trajectory, controller)] = read_run(job.out_dir / name)
    trajectories = job.trajectories
    ncol = len(trajectories)
    # The built-in controllers in their colours, then plug-ins (the batch's --ctrl FILE.py:NAME) in others.
    present = list(dict.fromkeys(controller for _, controller, _ in job.logs))
    order = [c for c in Controller.values() if c in present] + [c for c in present if c not in Controller.values()]
    plugins = [c for c in order if c not in _COLORS]
    color = {**_COLORS, **{c: f"C{(2 + i) % 10}" for i, c in enumerate(plugins)}}
    linestyle = {**_LINESTYLES, **{c: ("--", ":")[i % 2] for i, c in enumerate(plugins)}}
    legend_label = {**_CONTROLLER_LABELS, **{c: c for c in plugins}}
    figure_dir = job.out_dir / FIGURES_DIR
    with user_file(figure_dir, "create the folder"):
        figure_dir.mkdir(parents=True, exist_ok=True)
    label = f"{job.condition}"
    paths = []

    def save(fig, kind):
        number = _PAPER_FIGURES.get((job.condition, kind))
        fig.suptitle(f"{FIGURE_TITLES[kind]}, {label}" + (f" (cf. Fig. {number})" if number else ""))
        if kind != "tracking":  # fixed margins: tight_layout costs as much as drawing the curves
            fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.90, wspace=0.22, hspace=0.12)
        else:
            fig.subplots_adjust(left=0.0, right=0.97, bottom=0.02, top=0.86, wspace=0.05)
        path = inside(figure_dir, f"{job.condition}_{kind}.png")
        try:
            save_figure(fig, path, dpi=90)
        finally:
            plt.close(fig)
        paths.append(path)

    # tracking, 3D
    fig = plt.figure(figsize=(4.6 * ncol, 4.4))
    for c, t in enumerate(trajectories):
        ax = fig.add_subplot(1, ncol, c + 1, projection="3d")
        ax.computed_zorder = False  # draw in zorder, not by depth: the dashed reference stays on top
        reference = None
        for ctrl in order:
            run = runs.get((t, ctrl))
            if run is None:
                continue
            if reference is None:
                reference = run.reference_position_mm[::_stride(run)]
            p = run.platform_position_mm[::_stride(run)]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color[ctrl], ls=linestyle[ctrl], lw=1.2, zorder=2,
                    label=legend_label[ctrl])
        if reference is not None:
            ax.plot(reference[:, 0], reference[:, 1], reference[:, 2], "k--", lw=0.9, zorder=3, label="reference")
        ax.set_title(t)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
        ax.invert_zaxis()
        if c == 0:
            ax.legend(loc="upper left", fontsize=LEGEND_FONT_SIZE, handlelength=3)
    save(fig, "tracking")

    def grid(kind, ylabel, values):
        fig, axes = plt.subplots(3, ncol, sharex="col", figsize=(4.6 * ncol, 6.2), squeeze=False)
        for c, t in enumerate(trajectories):
            for ctrl in reversed(order):  # FOPID drawn last, on top
                run = runs.get((t, ctrl))
                if run is None:
                    continue
                k = _stride(run)
                y = values(run)[::k]
                for i in range(3):
                    axes[i][c].plot(run.time_s[::k], y[:, i], color=color[ctrl], ls=linestyle[ctrl], lw=0.8, alpha=0.85,
                                    label=legend_label[ctrl])
            axes[0][c].set_title(t)
            axes[-1][c].set_xlabel("t [s]")
            for i in range(3):
                axes[i][c].grid(alpha=0.3)
                if c == 0:
                    axes[i][c].set_ylabel(ylabel(i))
        axes[0][0].legend(loc="upper right", fontsize=LEGEND_FONT_SIZE, handlelength=3)
        save(fig, kind)

    grid("spatial_error", lambda i: f"e_{'xyz'[i]} [mm]", lambda r: r.reference_position_mm - r.platform_position_mm)
    grid("joint_error", lambda i: f"e_α{i + 1} [deg]", lambda r: np.degrees(r.reference_alpha_rad - r.alpha_rad))
    grid("torque", lambda i: f"τ{i + 1} [N·m]", lambda r: r.torque_nm)
    return paths


def write_figures(out_dir: str | Path, executor: Executor | None = None) -> list[Path]:
    """Draw every condition's figures from the logs of its completed runs (one executor job per condition)."""
    out = Path(out_dir)
    manifest = read_manifest(out)
    jobs = []
    for condition in Condition.values():
        runs = [r for r in manifest.get("runs", []) if r["condition"] == condition and r["status"] == "ok" and r.get("log")]
        if runs:
            trajectories = tuple(sorted({r["trajectory"] for r in runs}))
            jobs.append(FigureJob(out, condition, trajectories,
                                  tuple((r["trajectory"], r["controller"], r["log"]) for r in runs)))
    paths: list[Path] = []
    for result in (executor or SerialExecutor()).map_unordered(plot_condition, jobs):
        paths.extend(result)
    return sorted(paths)


def write_report(out_dir: str | Path, executor: Executor | None = None, figures: bool = True,
                 paper: Paper | None = None) -> Path:
    """Write ``report.md`` (and, with `figures`, ``figures/*.png``) for a batch folder; returns the report's path.

    Holds the folder's batch lock while it writes; every file is written whole (figures first,
    then the report), and ``batch.json`` records the report last (``"report": "report.md"``), so a
    report killed half-way leaves a manifest that says it is missing and no report of another batch.

    Raises
    ------
    ConfigError
        If the folder has no readable ``results.csv``, or its batch has not finished.
    OutputError
        If another process is writing the folder's batch.
    """
    out = Path(out_dir)
    with OutputLock(out, BATCH_LOCK, "a batch"):
        if not (out / RESULTS_FILE).exists():
            raise ConfigError(f"{out}: no {RESULTS_FILE} (run `deltasim batch --out {out}` first)")
        if read_manifest(out).get("status") == "running":
            raise ConfigError(f"{out}: its batch did not finish (batch.json says it is still running: was it killed?); "
                              f"run `deltasim batch --out {out}` again")
        if figures:
            write_figures(out, executor)
        path = inside(out, REPORT_FILE)
        write_text(path, build_report(out, paper=paper))
        mark_reported(out, REPORT_FILE)
    return path

