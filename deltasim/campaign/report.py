"""The campaign report: ``DIR/report.md``, ``DIR/statistics.json`` and ``DIR/figures/``, from the table alone.

`write_report(DIR)` reads the rows the folder holds (`deltasim.campaign.run.read_results`: the
parts, so a partial campaign can be reported too, and says so) and the campaign's description
stored in the table's metadata, computes `deltasim.campaign.stats.campaign_statistics` and
writes them out; ``deltasim campaign --report-only DIR`` does only this. Figures per trajectory:
the distribution of each index per controller (``distributions_<T>.png``), each index against
each uncertain parameter (``parameters_<T>.png``) and the failure map: the runs in the plane of
the two parameters most associated with divergence, diverged runs marked (``failures_<T>.png``).

Every index of eq. (43)-(46) is "lower is better" (errors, effort, tracking norms), so a paired
ratio first/second below 1 favours the first controller.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from deltasim.campaign.run import INDEX_COLUMNS, SUMMARY_COLUMNS, read_manifest, read_results, table_description
from deltasim.campaign.stats import campaign_statistics, index_value
from deltasim.errors import user_file
from deltasim.metrics import INDEX_UNITS, INDEXES
from deltasim.outputs import inside, safe_label, save_figure, write_json, write_text

__all__ = ["FIGURES_DIR", "REPORT_FILE", "STATISTICS_FILE", "render_report", "write_report"]

REPORT_FILE = "report.md"
STATISTICS_FILE = "statistics.json"
FIGURES_DIR = "figures"
UNITS = {**{c: INDEX_UNITS[c.split(".")[0]] for c in INDEX_COLUMNS}, "peak_torque_nm": "N m",
         "max_loop_closure_error_mm": "mm", "max_platform_tilt_deg": "deg"}
INDEX_TITLES = {"rmse_position": "RMSE position (eq. 43)", "rmse_joint": "RMSE joint (eq. 44)", "rms_torque": "RMS torque (eq. 45)",
                "tracking_norm": "tracking norm (eq. 45)", "global_tracking_norm": "global tracking norm (eq. 46)"}


def table_columns(table) -> dict[str, np.ndarray]:
    """A `pyarrow.Table`'s columns as numpy arrays (strings as object arrays)."""
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def write_report(out_dir: str | Path, figures: bool = True) -> Path:
    """Write ``report.md``, ``statistics.json`` and (with `figures`) ``figures/*.png`` into `out_dir`."""
    out = Path(out_dir)
    table = read_results(out)
    description = table_description(table)
    columns = table_columns(table)
    statistics = campaign_statistics(columns, description, seed=int(description.get("seed", 0)))
    figure_paths = write_figures(out / FIGURES_DIR, columns, description, statistics) if figures else []
    text = render_report(columns, description, statistics, read_manifest(out), [p.relative_to(out) for p in figure_paths])
    path = write_text(out / REPORT_FILE, text, "write the campaign report")
    write_json(out / STATISTICS_FILE, _jsonable(statistics), "write the campaign statistics", indent=1, sort_keys=True)
    return path


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# -- numbers as text -------------------------------------------------------------------------------
def _g(value: float, digits: int = 4) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


def _percent(value: float) -> str:
    return "–" if not math.isfinite(value) else f"{100 * value:.1f} %"


def _p(value: float) -> str:
    if not math.isfinite(value):
        return "–"
    return "p < 0.001" if value < 1e-3 else f"p = {value:.3f}"


def _value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _rows(statistics: dict, section: str, **match) -> list[dict]:
    return [r for r in statistics[section] if all(r.get(k) == v for k, v in match.items())]


# -- the document ----------------------------------------------------------------------------------
def render_report(columns: dict[str, np.ndarray], description: dict, statistics: dict, manifest: dict, figures: list[Path]) -> str:
    """The report's Markdown (see the module docstring)."""
    trajectories = description.get("trajectories") or sorted(set(columns["trajectory"]))
    controllers = description.get("controllers") or sorted(set(columns["controller"]))
    parameters = description.get("parameters", {})
    status = np.asarray(columns["status"])
    expected = int(description.get("samples", 0)) * len(trajectories) * len(controllers)
    lines = [f"# Campaign {description.get('name', '?')}: {description.get('samples', '?')} samples × "
             f"{', '.join(trajectories)} × {', '.join(controllers)}", ""]
    counts = ", ".join(f"{int(np.sum(status == s))} {s}" for s in ("ok", "diverged", "failed"))
    partial = "" if status.size == expected else f" **Partial: {status.size} of {expected} runs so far** (finish with `--resume`)."
    lines += [f"Generated by `deltasim campaign` from the folder's results table alone: {status.size} runs ({counts}).{partial}", ""]
    sessions = manifest.get("sessions", [])
    if sessions:
        wall = sum(s.get("wall_time_s", 0.0) for s in sessions)
        engines = "; ".join(f"{s.get('engine', '?')} with {s.get('workers', '?')} worker(s), {s.get('wall_time_s', 0):.0f} s "
                            f"({s.get('tasks_run', 0)} tasks)" for s in sessions)
        cpu = sum(s.get("task_cpu_time_s", 0.0) for s in sessions)
        runs = sum(s.get("runs", 0) for s in sessions)
        cost = f" The tasks used {cpu:.0f} CPU s of the workers ({cpu / runs:.2f} s per run)." if cpu and runs else ""
        lines += [f"Wall time of the runs: {wall:.0f} s over {len(sessions)} session(s): {engines}.{cost}", ""]
    lines += [f"- Base scenario: {description.get('scenario', '?')}.",
              f"- Seed {description.get('seed', '?')}; every sample's draw is shared by all controllers and trajectories "
              "(common random numbers), so controllers are compared sample by sample.",
              f"- Gains `{description.get('gains', '?')}`, CTC parameters `{description.get('model', '?')}`, "
              f"FOPID derivative `{description.get('fopid_derivative', '?')}`; up to {description.get('chunk_size', '?')} samples per task."]
    fixed = description.get("fixed", {})
    if fixed:
        lines.append("- Fixed: " + ", ".join(f"`{k}` = {_value(v)}" for k, v in fixed.items()) + ".")
    lines.append("")
    if parameters:
        lines += ["| uncertain parameter | distribution | drawn range |", "|:--|:--|:--|"]
        for key, info in parameters.items():
            values = columns.get(key)
            drawn = (f"{_g(float(np.min(values)))} – {_g(float(np.max(values)))}" if values is not None and info.get("type") != "str"
                     and len(values) else "–")
            lines.append(f"| `{key}` | {info.get('distribution', '?')} | {drawn} |")
        lines.append("")

    lines += ["## Divergence probability", "",
              "A run *diverges* when it leaves the simulator's envelope (NaN, runaway torque above 500 N·m, a loop open "
              "by more than 1 mm); *failed* runs could not run at all and are left out of the probability. The interval "
              "is the 95 % Wilson score interval.", "",
              "| trajectory | controller | runs | diverged | P(diverge) | 95 % interval | failed |", "|:--|:--|--:|--:|--:|:--|--:|"]
    for r in statistics["failures"]:
        lines.append(f"| {r['trajectory']} | {r['controller']} | {r['runs']} | {r['diverged']} | {_percent(r['probability'])} | "
                     f"{_percent(r['low'])} – {_percent(r['high'])} | {r['failed']} |")
    lines.append("")
    paired = [r for r in statistics.get("paired_failures", []) if r["only_first"] + r["only_second"] + r["both"]]
    if paired:
        lines += ["Paired by sample: the samples where only one controller diverged, and the exact McNemar test of that split "
                  "(is one controller's divergence more likely on the same samples?).", "",
                  "| trajectory | only the first | only the second | both | neither | McNemar |", "|:--|:--|:--|--:|--:|:--|"]
        for r in paired:
            lines.append(f"| {r['trajectory']} | {r['first']}: {r['only_first']} | {r['second']}: {r['only_second']} | {r['both']} | "
                         f"{r['neither']} | {_p(r['p'])} |")
        lines.append("")

    lines += ["## Indexes over the completed runs", "",
              "Mean, median and the 5th–95th percentile range of every index and signal of eq. (43)–(46) and of the "
              "run's envelope, per controller.", ""]
    for trajectory in trajectories:
        lines += [f"### {trajectory}", "", "| index | signal | unit | " + " | ".join(f"{c} mean | {c} median | {c} 5–95 %" for c in controllers) + " |",
                  "|:--|:--|:--|" + "--:|--:|:--|" * len(controllers)]
        for column in (*INDEX_COLUMNS, *SUMMARY_COLUMNS):
            index, _, signal = column.partition(".")
            cells = []
            for controller in controllers:
                (r,) = _rows(statistics, "summary", trajectory=trajectory, controller=controller, column=column)
                cells.append(f"{_g(r['mean'])} | {_g(r['median'])} | {_g(r['p5'])} – {_g(r['p95'])}")
            lines.append(f"| {index} | {signal or '–'} | {UNITS.get(column, '')} | " + " | ".join(cells) + " |")
        lines.append("")

    compare = description.get("compare")
    if compare:
        first, second = compare
        lines += [f"## {first.upper()} / {second.upper()}, paired by sample", "",
                  f"The ratio of the mean {first} value to the mean {second} value over the samples both completed, with its "
                  "95 % bootstrap confidence interval (BCa; samples resampled with their two runs together), and the share of "
                  f"samples where each controller has the lower value (lower is better for every index). A ratio below 1 favours {first}.", ""]
        for trajectory in trajectories:
            lines += [f"### {trajectory}", "", f"| index | signal | {first}/{second} | 95 % CI | {first} lower | {second} lower | pairs |",
                      "|:--|:--|--:|:--|--:|--:|--:|"]
            for r in _rows(statistics, "ratios", trajectory=trajectory):
                index, _, signal = r["column"].partition(".")
                interval = f"{_g(r['low'])} – {_g(r['high'])}" if math.isfinite(r["low"]) else "–"
                lines.append(f"| {index} | {signal or '–'} | {_g(r['ratio'])} | {interval} | "
                             f"{_percent(r['first_lower'])} | {_percent(r['second_lower'])} | {r['n']} |")
            lines.append("")

    numeric = [k for k, v in parameters.items() if v.get("type") != "str"]
    if numeric:
        lines += ["## Sensitivity: which parameter drives which index", "",
                  "Spearman's rank correlation ρ of each index (the mean over its signals) with each uncertain parameter over "
                  "the completed runs, with its two-sided p-value. With many pairs tested, about one in twenty of those with "
                  "no real effect still shows p < 0.05; **bold**: p < 0.001.", ""]
        for trajectory in trajectories:
            for controller in controllers:
                lines += [f"### {trajectory}, {controller}", "", "| index | " + " | ".join(f"`{k}`" for k in numeric) + " |",
                          "|:--|" + ":-:|" * len(numeric)]
                for index in INDEXES:
                    cells = []
                    for key in numeric:
                        (r,) = _rows(statistics, "sensitivity", trajectory=trajectory, controller=controller, index=index, parameter=key)
                        cell = f"{r['rho']:+.2f} ({_p(r['p'])})" if math.isfinite(r["rho"]) else "–"
                        cells.append(f"**{cell}**" if math.isfinite(r["p"]) and r["p"] < 1e-3 else cell)
                    lines.append(f"| {index} | " + " | ".join(cells) + " |")
                lines.append("")

    if statistics.get("categories"):
        lines += ["## Named parameters", "", "The mean of each index (over its signals) for each value a named parameter took.", "",
                  "| trajectory | controller | parameter | value | runs | diverged | " + " | ".join(INDEXES) + " |",
                  "|:--|:--|:--|:--|--:|--:|" + "--:|" * len(INDEXES)]
        for r in statistics["categories"]:
            lines.append(f"| {r['trajectory']} | {r['controller']} | `{r['parameter']}` | {r['value']} | {r['runs']} | {r['diverged']} | "
                         + " | ".join(_g(r["means"][index]) for index in INDEXES) + " |")
        lines.append("")
        ratios = statistics.get("category_ratios", [])
        if ratios:
            first, second = ratios[0]["first"], ratios[0]["second"]
            lines += [f"The paired ratio {first}/{second} of each index (mean over its signals) within each value, with its 95 % "
                      "bootstrap interval and the share of samples where each controller is lower:", "",
                      f"| trajectory | parameter | value | index | {first}/{second} | 95 % CI | {first} lower | {second} lower | pairs |",
                      "|:--|:--|:--|:--|--:|:--|--:|--:|--:|"]
            for r in ratios:
                interval = f"{_g(r['low'])} – {_g(r['high'])}" if math.isfinite(r["low"]) else "–"
                lines.append(f"| {r['trajectory']} | `{r['parameter']}` | {r['value']} | {r['index']} | {_g(r['ratio'])} | {interval} | "
                             f"{_percent(r['first_lower'])} | {_percent(r['second_lower'])} | {r['n']} |")
            lines.append("")

    lines += ["## Where runs diverge", ""]
    any_divergence = False
    for region in statistics["divergence"]:
        if not region["diverged"]:
            continue
        any_divergence = True
        lines += [f"### {region['trajectory']}, {region['controller']}: {region['diverged']} of {region['runs']} runs", ""]
        if region["parameters"]:
            lines += ["| parameter | diverged runs' range | sampled range | ρ with divergence | divergence rate per quintile |",
                      "|:--|:--|:--|:-:|:--|"]
            for key, info in region["parameters"].items():
                rates = ", ".join(f"{_g(b['low'], 3)}–{_g(b['high'], 3)}: {b['diverged']}/{b['runs']}" for b in info["bins"])
                rho = f"{info['rho']:+.2f} ({_p(info['p'])})" if math.isfinite(info["rho"]) else "–"
                lines.append(f"| `{key}` | {_g(info['diverged_range'][0])} – {_g(info['diverged_range'][1])} | "
                             f"{_g(info['range'][0])} – {_g(info['range'][1])} | {rho} | {rates} |")
            box = region["box"]
            lines += ["", f"The box spanned by the diverged runs holds {box['runs_inside']} runs, of which {box['diverged_inside']} "
                      f"({_percent(box['diverged_inside'] / box['runs_inside'])}) diverged.", ""]
    if not any_divergence:
        lines += ["No run diverged.", ""]
    logs = [v for v in np.asarray(columns.get("log", []), dtype=object) if v]
    if logs:
        lines += [f"The MCAP logs of {len(logs)} run(s) are in `logs/` (`deltasim replay logs/<name>.mcap --plot`).", ""]

    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{p.stem}]({p.as_posix()})" for p in figures]
        lines.append("")
    return "\n".join(lines)


# -- figures -------------------------------------------------------------------------------------
def _safe(name: str) -> str:
    return safe_label(name, 64)


def write_figures(folder: Path, columns: dict[str, np.ndarray], description: dict, statistics: dict) -> list[Path]:
    """The report's figures (module docstring), one set per trajectory; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with user_file(folder, "create the folder"):
        folder.mkdir(parents=True, exist_ok=True)
    trajectories = description.get("trajectories") or sorted(set(columns["trajectory"]))
    controllers = description.get("controllers") or sorted(set(columns["controller"]))
    numeric = [k for k, v in description.get("parameters", {}).items() if v.get("type") != "str" and k in columns]
    status = np.asarray(columns["status"])
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    indexes = {index: index_value(columns, index, signals) for index, signals in INDEXES.items()}
    paths: list[Path] = []

    def save(fig, name: str, tight: bool = True) -> None:
        if tight:
            fig.tight_layout()
        else:  # tight_layout costs seconds on a grid of panels
            fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.93, wspace=0.35, hspace=0.35)
        paths.append(save_figure(fig, inside(folder, name), dpi=90))
        plt.close(fig)

    for trajectory in trajectories:
        rows = np.asarray(columns["trajectory"]) == trajectory
        ok = rows & (status == "ok")
        by_controller = {c: ok & (np.asarray(columns["controller"]) == c) for c in controllers}

        fig, axes = plt.subplots(1, len(indexes), figsize=(3.2 * len(indexes), 3.0), squeeze=False)
        for ax, (index, value) in zip(axes[0], indexes.items()):
            finite = value[ok][np.isfinite(value[ok])]
            bins = np.histogram_bin_edges(finite, bins=30) if finite.size else 10
            for i, (controller, mask) in enumerate(by_controller.items()):
                ax.hist(value[mask], bins=bins, histtype="step", color=colours[i % len(colours)], label=controller, linewidth=1.4)
            ax.set_title(INDEX_TITLES[index], fontsize=9)
            ax.set_xlabel(f"mean over signals ({INDEX_UNITS[index]})", fontsize=8)
            ax.set_ylabel("runs", fontsize=8)
        axes[0][0].legend(fontsize=8)
        fig.suptitle(f"{trajectory}: distribution of each index per controller", fontsize=10)
        save(fig, f"distributions_{_safe(trajectory)}.png")

        if numeric:
            fig, axes = plt.subplots(len(indexes), len(numeric), figsize=(2.6 * len(numeric), 2.1 * len(indexes)), squeeze=False)
            for r, (index, value) in enumerate(indexes.items()):
                for c, key in enumerate(numeric):
                    ax = axes[r][c]
                    x = np.asarray(columns[key], float)
                    for i, (controller, mask) in enumerate(by_controller.items()):
                        ax.plot(x[mask], value[mask], ".", markersize=3, alpha=0.6, color=colours[i % len(colours)], label=controller)
                    if r == len(indexes) - 1:
                        ax.set_xlabel(key, fontsize=8)
                    if c == 0:
                        ax.set_ylabel(f"{index}\n({INDEX_UNITS[index]})", fontsize=8)
                    ax.tick_params(labelsize=7)
            axes[0][0].legend(fontsize=7)
            fig.suptitle(f"{trajectory}: each index (mean over signals) against each uncertain parameter", fontsize=10)
            save(fig, f"parameters_{_safe(trajectory)}.png", tight=False)

            pair = _failure_axes(statistics, trajectory, numeric)
            fig, axes = plt.subplots(1, len(controllers), figsize=(4.0 * len(controllers), 3.6), squeeze=False)
            for ax, controller in zip(axes[0], controllers):
                mine = rows & (np.asarray(columns["controller"]) == controller) & (status != "failed")
                diverged = mine & (status == "diverged")
                x = np.asarray(columns[pair[0]], float)
                y = np.asarray(columns[pair[1]], float) if len(pair) > 1 else np.zeros_like(x)
                ax.plot(x[mine & ~diverged], y[mine & ~diverged], ".", color="0.6", markersize=4, label="ok")
                ax.plot(x[diverged], y[diverged], "x", color="tab:red", markersize=6, label="diverged")
                ax.set_xlabel(pair[0], fontsize=8)
                ax.set_ylabel(pair[1] if len(pair) > 1 else "", fontsize=8)
                ax.set_title(f"{controller}: {int(diverged.sum())} of {int(mine.sum())} diverged", fontsize=9)
                ax.legend(fontsize=7)
            fig.suptitle(f"{trajectory}: failure map in the two parameters most associated with divergence", fontsize=10)
            save(fig, f"failures_{_safe(trajectory)}.png")
    return paths


def _failure_axes(statistics: dict, trajectory: str, numeric: list[str]) -> list[str]:
    """The (at most two) parameters with the largest |ρ| with divergence over the controllers."""
    strength = dict.fromkeys(numeric, 0.0)
    for region in statistics["divergence"]:
        if region["trajectory"] != trajectory:
            continue
        for key, info in region["parameters"].items():
            if math.isfinite(info["rho"]):
                strength[key] = max(strength[key], abs(info["rho"]))
    ranked = sorted(numeric, key=lambda k: -strength[k])
    return ranked[:2]
