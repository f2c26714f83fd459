"""`python -m bench.report` (``make report``): bench/results/REPORT.md and its plots, from the result JSON.

Generated, never edited: it reads ``stages.json``, ``accuracy.json``, ``peers.json`` and ``daemon.json`` (any
that exist) and writes ``REPORT.md``, ``confusion.png``, ``latency.png``, ``cpu_vs_accuracy.png`` and copies
the training curves the model training wrote beside the models (``models/<name>-report/curves.png``).
Every figure's footer names the machine and the data it came from.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import accuracy, common, daemon_bench, peers, stages
from handd.learn.evaluate import draw_confusion

PARTS = ("stages", "accuracy", "peers", "daemon")


def load(folder: Path) -> dict[str, dict[str, Any]]:
    found = {}
    for part in PARTS:
        path = folder / f"{part}.json"
        if path.is_file():
            found[part] = common.read_json(path)
    return found


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _footer(fig: Any, result: dict[str, Any], more: Sequence[dict[str, Any]] = ()) -> None:
    m = result["machine"]
    where = f"{m['cpu']}, {m['cores']} cores, {m['os']}, Python {m['python']}"
    data = "; and ".join(common.data_line(r["data"]) for r in (result, *more))
    fig.text(
        0.01, 0.005, f"{where} | data: {data}", fontsize=6.5, color="0.35", ha="left", va="bottom", wrap=True
    )


def confusion_panels(results: dict[str, dict[str, Any]]) -> list[tuple[str, list[list[int]], dict[str, Any]]]:
    """(title, matrix, result it came from) for handd on every clip and each system on the peer sample."""
    panels = []
    if "accuracy" in results:
        for row in results["accuracy"]["rows"]:
            if row["precision"] == "int8":
                title = f"handd {row['model']} ({row['rule']}), {row['accuracy']['clips']} clips"
                panels.append((title, row["accuracy"]["confusion"], results["accuracy"]))
    if "peers" in results:
        for row in results["peers"]["systems"]:
            if row["system"].startswith("handd-") and "accuracy" in results:
                continue
            panels.append(
                (f"{row['name']}, {row['clips']} clips", row["accuracy"]["confusion"], results["peers"])
            )
    return panels


def plot_confusions(results: dict[str, dict[str, Any]], path: Path) -> bool:
    panels = confusion_panels(results)
    if not panels:
        return False
    plt = _plt()
    columns = min(3, len(panels))
    rows = (len(panels) + columns - 1) // columns
    fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 4.4 * rows + 0.4), squeeze=False)
    for ax, (title, matrix, _) in zip(axes.flat, panels, strict=False):
        draw_confusion(ax, np.array(matrix), title, font_size=8)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle("Confusion matrices (rows: true label; colour: share of the row)", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    sources = list({id(result): result for _, _, result in panels}.values())
    _footer(fig, sources[0], sources[1:])
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_latency(results: dict[str, dict[str, Any]], path: Path) -> bool:
    if "stages" not in results and "daemon" not in results:
        return False
    plt = _plt()
    panels = int("stages" in results) + int("daemon" in results)
    fig, axes = plt.subplots(1, panels, figsize=(7 * panels, 4.6), squeeze=False)
    ax_index = 0
    if "stages" in results:
        ax = axes[0, ax_index]
        ax_index += 1
        rows = [r for r in results["stages"]["rows"] if r["threads"] == 1]
        data = [r["chain_ms"] for r in rows]
        names = [f"{r['model']}\nXNNPACK {'on' if r['xnnpack'] else 'off'}" for r in rows]
        if data:
            ax.boxplot(data, whis=(1, 99), showfliers=False)
            ax.set_xticks(range(1, len(names) + 1), names, fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("ms per window (log scale)")
        ax.set_title(
            "Whole chain per window (each model's length), 1 thread (resample 48->16 kHz, feature, invoke, "
            "decision);\n"
            "box: quartiles and median, whiskers: p1-p99",
            fontsize=8,
        )
        ax.grid(axis="y", alpha=0.3)
    if "daemon" in results:
        ax = axes[0, ax_index]
        fast = results["daemon"]["fast"]
        latency = fast["latency_ms"]
        compute = fast["compute_ms"]
        if latency:
            ax.hist(latency, bins=40, alpha=0.7, label=f"latency from speech end ({len(latency)} utterances)")
        if compute:
            ax.hist(compute, bins=40, alpha=0.7, label="compute per window (feature + classifier)")
        ax.set_xlabel("ms")
        ax.set_ylabel("utterances")
        ax.set_title(
            f"`handd replay` of {fast['audio_s'] / 60:.1f} min: per-utterance latency and compute", fontsize=8
        )
        if latency or compute:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no utterances", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, results.get("stages") or results["daemon"])
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_cpu_vs_accuracy(results: dict[str, dict[str, Any]], path: Path) -> bool:
    if "peers" not in results or not results["peers"]["systems"]:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 5.2))
    placed: list[tuple[float, float]] = []
    for row in results["peers"]["systems"]:
        cpu = row["cpu_per_clip"]["mean_ms"]
        balanced = 100 * common.balanced_value(row["accuracy"])
        marker = "o" if row["system"].startswith("handd-") else "s"
        ax.scatter([cpu], [balanced], s=30 + row["memory"]["peak_rss_mb"] / 2, marker=marker, alpha=0.7)
        # Labels of points that sit on top of each other (the two handd rules often do) are stacked.
        near = sum(abs(np.log10(cpu / c)) < 0.15 and abs(balanced - b) < 4 for c, b in placed)
        placed.append((cpu, balanced))
        name = row["name"].replace(" (classify: top label)", " (top label)")
        ax.annotate(name, (cpu, balanced), textcoords="offset points", xytext=(7, 3 - 10 * near), fontsize=7)
    ax.set_xscale("log")
    cpus = [row["cpu_per_clip"]["mean_ms"] for row in results["peers"]["systems"]]
    ax.set_xlim(min(cpus) / 2, max(cpus) * 6)
    ax.set_xlabel("CPU ms per clip (mean, 1 thread, log scale)")
    ax.set_ylabel("speaker-balanced 9-class accuracy, %")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3, which="both")
    ax.set_title("CPU against accuracy, same clips, same machine (marker area ~ peak RSS)", fontsize=9)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, results["peers"])
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def training_curves(folder: Path, models: Path = common.MODELS) -> list[tuple[str, str]]:
    """Copy ``models/<name>-report/curves.png`` (the model training's plots) into ``folder``."""
    copied = []
    for name in stages.MODEL_NAMES:
        for candidate in (models / f"{name}-report" / "curves.png", models / f"{name}_curves.png"):
            if candidate.is_file():
                target = folder / f"training_{name}.png"
                shutil.copyfile(candidate, target)
                copied.append((name, target.name))
                break
    return copied


def headline(results: dict[str, dict[str, Any]]) -> list[str]:
    """The comparison that matters, in sentences."""
    lines = []
    p = results.get("peers")
    if p and p["ratios"]:
        lines.append(f"Side by side on {common.data_line(p['data'])}; one thread each:")
        lines.append("")
        for name in dict.fromkeys(r["handd"] for r in p["ratios"]):
            ours = next(r for r in p["systems"] if r["name"] == name)
            a, c, m = ours["accuracy"], ours["cpu_per_clip"], ours["memory"]
            lines.append(
                f"- **{ours['name']}**: {common.balanced_label(a)} {common.balanced_cell(a)}, unknown "
                f"accepted {common.balanced_cell(a, 'unknown_accepted')}, "
                f"{c['mean_ms']:.2f} ms CPU per clip, "
                f"{m['model_rss_mb']:.0f} MB RSS added by loading it, peak RSS {m['peak_rss_mb']:.0f} MB."
            )
        ours_name = p["ratios"][0]["handd"]
        for r in (r for r in p["ratios"] if r["handd"] == ours_name):
            peer = next(s for s in p["systems"] if s["name"] == r["peer"])
            pa, pc, pm = peer["accuracy"], peer["cpu_per_clip"], peer["memory"]
            lines.append(
                f"- **{peer['name']}**: {common.balanced_label(pa)} {common.balanced_cell(pa)} "
                f"({100 * r['balanced_accuracy_handd_minus_peer']:+.1f} points for {ours_name}), "
                f"unknown accepted {common.balanced_cell(pa, 'unknown_accepted')}, "
                f"{pc['mean_ms']:.1f} ms CPU per clip "
                f"(**{r['peer_cpu_over_handd']:g}x** handd's), {pm['model_rss_mb']:.0f} MB RSS added, "
                f"peak RSS {pm['peak_rss_mb']:.0f} MB."
            )
    s = results.get("stages")
    if s:
        for key, c in s["xnnpack_choice"].items():
            if c["threads"] == 1:
                lines.append(
                    f"- {key}: XNNPACK {'on' if c['choose_xnnpack'] else 'off'} is faster "
                    f"(invoke median {c['invoke_median_ms_xnnpack_on']:.3f} ms on, "
                    f"{c['invoke_median_ms_xnnpack_off']:.3f} ms off)."
                )
        for row in s["rows"]:
            if row["threads"] == 1 and not row["xnnpack"]:
                on = next(
                    r for r in s["rows"] if r["model"] == row["model"] and r["threads"] == 1 and r["xnnpack"]
                )
                off_fi, on_fi = row["stages"]["feature+inference"], on["stages"]["feature+inference"]
                cpu = on["stages"].get("feature+inference cpu")
                lines.append(
                    f"- {row['model']}, 1 thread: feature + inference per "
                    f"{row.get('window_s', 1.0):g} s window, median / p99: "
                    f"{off_fi['median_ms']:.3f} / {off_fi['p99_ms']:.3f} ms with XNNPACK off, "
                    f"{on_fi['median_ms']:.3f} / {on_fi['p99_ms']:.3f} ms on"
                    + (f" ({cpu['median_ms']:.3f} ms of CPU, median, XNNPACK on)." if cpu else ".")
                )
        blas = {
            (b["feature_kind"], b["openblas_threads"]): b["feature"]
            for b in s.get("feature_blas_threads", [])
            if "feature" in b
        }
        for kind in sorted({k for k, _ in blas}):
            many_key = next((t for k, t in blas if k == kind and t != "1"), None)
            if many_key and (kind, "1") in blas:
                many, one = blas[(kind, many_key)], blas[(kind, "1")]
                lines.append(
                    f"- {kind} feature alone, median / p99: {many['median_ms']:.3f} / {many['p99_ms']:.3f} ms"
                    f" with {many_key} OpenBLAS threads, {one['median_ms']:.3f} / {one['p99_ms']:.3f} ms"
                    " with `OPENBLAS_NUM_THREADS=1` (what handd sets)."
                )
    d = results.get("daemon")
    if d and d["notes"]:
        lines.append(
            "- Daemon: some runs failed (see The whole daemon below); its numbers are not quoted here."
        )
    elif d:
        f, stream = d["fast"], d["stream"]
        lines.append(
            f"- Daemon (`handd replay`, {f['audio_s'] / 60:.1f} min): {f['replay_speed_x']:g}x real time, "
            f"{f['cpu_s_per_audio_s']:.4f} CPU s per audio s, peak RSS {f['peak_rss_mb']:.0f} MB; "
            f"real-time paced: {d['realtime']['cpu_s_per_audio_s']:.4f} CPU s per audio s."
        )
        if "error" not in stream:
            lines.append(
                f"- Stream (`handd eval stream`): recall {common.pct(stream['recall'])}, "
                f"{stream['false_movements_per_hour']} false movements per hour, latency p50 / p95 "
                f"{stream['latency_p50_ms']} / {stream['latency_p95_ms']} ms."
            )
    return lines


def build(folder: Path = common.RESULTS, models: Path = common.MODELS) -> Path:
    """Write ``REPORT.md`` and the plots in ``folder`` from the result files there; returns its path."""
    results = load(folder)
    page = [
        "# handd benchmark report",
        "",
        f"Generated by `python -m bench.report` from `bench/results/*.json` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Do not edit: rerun `make bench`.",
        "",
    ]
    if not results:
        page.append("No results yet: run `make bench`.")
    else:
        any_result = next(iter(results.values()))
        page += [f"Machine: {common.machine_line(any_result['machine'])}.", ""]
        run_file = folder / "run.json"
        if run_file.is_file():
            last = common.read_json(run_file)
            command = " ".join(["python -m bench.run", *last["argv"]])
            page += [
                f"Last run: `{command}` ({', '.join(last['parts'])}) took {last['minutes']:.1f} min, "
                f"finished {last['finished']}. Parts not in it keep their earlier results (each table "
                "names its own data and machine).",
                "",
            ]
        lines = headline(results)
        if lines:
            page += ["## Headline", "", *lines, ""]
    if "peers" in results:
        page += ["## handd and its peers, side by side", "", peers.markdown(results["peers"])]
    if "accuracy" in results:
        page += ["## handd's models on every clip", "", accuracy.markdown(results["accuracy"])]
    if "stages" in results:
        page += ["## Per-stage cost per window", "", stages.markdown(results["stages"])]
    if "daemon" in results:
        page += ["## The whole daemon", "", daemon_bench.markdown(results["daemon"])]
    figures = [
        ("confusion.png", "Confusion matrices", plot_confusions),
        ("latency.png", "Latency distributions", plot_latency),
        ("cpu_vs_accuracy.png", "CPU against accuracy", plot_cpu_vs_accuracy),
    ]
    plotted = [(name, title) for name, title, plot in figures if plot(results, folder / name)]
    if plotted:
        page += ["## Plots", ""]
        page += [f"### {title}\n\n![{title}]({name})\n" for name, title in plotted]
    curves = training_curves(folder, models)
    if curves:
        page += ["## Training curves", "", "Written by `handd train` beside the model (copied here):", ""]
        page += [f"![training curves, {name}]({file})\n" for name, file in curves]
    else:
        page += ["## Training curves", "", "Not found (`models/<name>-report/curves.png`).", ""]
    path = folder / "REPORT.md"
    path.write_text("\n".join(page).rstrip() + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.report", description=__doc__)
    parser.add_argument("--results", type=Path, default=common.RESULTS)
    parser.add_argument("--models", type=Path, default=common.MODELS)
    args = parser.parse_args(argv)
    print(build(args.results, args.models))
    return 0


if __name__ == "__main__":
    sys.exit(main())
