"""The benchmark's tables and report text at each family's default knob: mean ± std of
`TABLE_KEYS` per controller (Markdown and CSV), the winners per metric, the learned
controllers' verdicts against paper EMC, the perturbed-plant rows."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from typing import Any

from flexjax.metrics import METRIC_KEYS

TABLE_KEYS = ("loss", *METRIC_KEYS)
HIGHER_IS_BETTER = ("reduction_mode1_pct", "reduction_mode2_pct")
PRIVILEGED_MARK = "†"


# --------------------------------------------------------------------------- tables


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf"
        return f"{value:.4g}"
    return str(value)


def summaries(evaluation: Any, names: list[str], sets: tuple[str, ...]) -> dict[str, dict]:
    return {name: evaluation.summary(name, sets) for name in names}


def markdown_table(table: Mapping[str, Mapping[str, Any]], privileged: set[str]) -> str:
    """Controllers as rows, mean ± std of TABLE_KEYS as columns."""
    head = ["controller", *TABLE_KEYS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in table.items():
        label = name + (f" {PRIVILEGED_MARK}" if name in privileged else "")
        cells = [label]
        for key in TABLE_KEYS:
            mean, std = row.get(key), row.get(f"{key}.std")
            cells.append(_fmt(mean) if std is None else f"{_fmt(mean)} ± {_fmt(std)}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def csv_text(table: Mapping[str, Mapping[str, Any]], privileged: set[str]) -> str:
    buffer = io.StringIO()
    columns = ["controller", "privileged", "n_runs", "n_diverged"]
    for key in TABLE_KEYS:
        columns += [key, f"{key}.std"]
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for name, row in table.items():
        values = [name, int(name in privileged), row["n_runs"], row["n_diverged"]]
        values += ["" if row.get(k) is None else repr(float(row[k])) for k in columns[4:]]
        writer.writerow(values)
    return buffer.getvalue()


def winners(table: Mapping[str, Mapping[str, Any]], exclude: set[str]) -> dict[str, str]:
    """The best controller per metric among those not in `exclude` (lower is better
    except for the reductions; "none" is excluded from the voltage metrics, where it
    trivially wins)."""
    out = {}
    for key in TABLE_KEYS:
        scores = {
            n: r[key]
            for n, r in table.items()
            if n not in exclude
            and r.get(key) is not None
            and not (n == "none" and key.startswith(("v_", "control")))
        }
        if scores:
            pick = max if key in HIGHER_IS_BETTER else min
            out[key] = pick(scores, key=scores.get)
    return out


def report_text(
    table: dict, perturbed: dict, privileged: set[str], rl: list[str], header: str
) -> str:
    """The report: winners per metric, the RL-vs-EMC verdict, equal-voltage rows."""
    fair = winners(table, exclude=privileged)
    lines = [header, "", "## Winners (non-privileged controllers, nominal sets)", ""]
    lines += [f"- `{key}`: **{name}** ({_fmt(table[name][key])})" for key, name in fair.items()]
    emc = table["paper_emc"]
    lines += ["", "## Does a learned controller beat paper EMC?", ""]
    if not rl:
        lines.append("No RL agent was evaluated.")
    for algo in rl:
        row = table[algo]
        better = [k for k in TABLE_KEYS if _better(row.get(k), emc.get(k), k)]
        worse = [k for k in TABLE_KEYS if _better(emc.get(k), row.get(k), k)]
        verdict = "beats" if _better(row.get("loss"), emc.get("loss"), "loss") else "does not beat"
        lines.append(
            f"- **{algo} {verdict} paper EMC on the loss** ({_fmt(row.get('loss'))} vs "
            f"{_fmt(emc.get('loss'))}), at v_peak {_fmt(row.get('v_peak'))} V vs "
            f"{_fmt(emc.get('v_peak'))} V. Better on: {', '.join(better) or 'nothing'}; "
            f"worse on: {', '.join(worse) or 'nothing'}."
        )
        matched = table.get(f"{algo}_clipped")
        if matched is not None:
            verdict = (
                "beats"
                if _better(matched.get("loss"), emc.get("loss"), "loss")
                else "does not beat"
            )
            lines.append(
                f"  - held to paper EMC's peak voltage member by member: {verdict} it on the "
                f"loss ({_fmt(matched.get('loss'))}), rms_residual_mm "
                f"{_fmt(matched.get('rms_residual_mm'))} vs {_fmt(emc.get('rms_residual_mm'))}."
            )
    tuned = table.get("tuned_emc")
    if tuned is not None:
        lines += [
            "",
            "## Tuned EMC",
            "",
            f"- loss {_fmt(tuned.get('loss'))} vs paper EMC {_fmt(emc.get('loss'))}, at v_peak "
            f"{_fmt(tuned.get('v_peak'))} V (paper EMC {_fmt(emc.get('v_peak'))} V).",
        ]
        if "tuned_emc_clipped" in table:
            m = table["tuned_emc_clipped"]
            lines.append(
                f"- held to paper EMC's peak voltage: loss {_fmt(m.get('loss'))}, rms_residual_mm "
                f"{_fmt(m.get('rms_residual_mm'))}."
            )
    lines += ["", "## Robustness (perturbed plants)", ""]
    lines.append("| controller | loss | rms_residual_mm | settling_s | v_peak | diverged |")
    lines.append("|---|---|---|---|---|---|")
    for name, row in perturbed.items():
        lines.append(
            f"| {name} | {_fmt(row.get('loss'))} | {_fmt(row.get('rms_residual_mm'))} | "
            f"{_fmt(row.get('settling_s'))} | {_fmt(row.get('v_peak'))} | "
            f"{row['n_diverged']}/{row['n_runs']} |"
        )
    if privileged:
        lines += [
            "",
            f"{PRIVILEGED_MARK} privileged: reads the exact sensor rate (ideal velocity).",
        ]
    return "\n".join(lines) + "\n"


def _better(a: Any, b: Any, key: str) -> bool:
    if a is None or b is None:
        return False
    return a > b if key in HIGHER_IS_BETTER else a < b
