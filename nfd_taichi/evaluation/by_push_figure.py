"""The success-after-each-push figure of a rollout report, drawn from its summary rows alone
(``mean_success_by_push``, ``se_success_by_push`` and the labelling fields), so it redraws
from the report's JSON."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

from .figure_style import MAX_LINES, panels_of, pyplot, save_figure, series_style, strip_hash

_POLICY = re.compile(r"\b(policy|transporter) ([0-9a-f]{8})\b")


def policy_names(policies: list[dict] | None) -> dict[str, str]:
    """Tag -> name of each policy of a report (``transporter_1k.pt`` -> ``1k``)."""
    names = {}
    for p in policies or []:
        stem = Path(p["path"]).stem
        names[p["tag"]] = stem.removeprefix("transporter_") if "_" in stem else stem
    return names


def _words(term: str, policies: dict[str, str]) -> str:
    """A budget or scene term for a legend: policy tags by name, ``a_b`` as ``a b``."""
    term = _POLICY.sub(lambda m: f"{m[1]} {policies.get(m[2], m[2])}", term)
    return term.replace("_", " ").replace("=", " ")


def series_labels(rows: list[dict], policies: list[dict] | None = None) -> list[str]:
    """A legend label per row: model and planner, the scene, and the budget terms that set it
    apart from the rows of the same model and planner in its (split, setting); no weights
    tags, policies by name where ``policies`` (the report's) names them."""
    names = policy_names(policies)

    def peers(r: dict) -> list[dict]:
        key = (r["split"], r["setting"], r.get("model"), r["planner"])
        return [q for q in rows if (q["split"], q["setting"], q.get("model"), q["planner"]) == key]

    labels = []
    for r in rows:
        common = set.intersection(*(set(q["budget"].split(", ")) for q in peers(r)))
        model = strip_hash(r.get("model") or "")
        label = r["planner"] if model.startswith("none") or not model else f"{model} {r['planner']}"
        terms = [_words(t, names) for t in (r.get("scene") or "").split(",") if t]
        terms += [_words(t, names) for t in r["budget"].split(", ") if t not in common]
        labels.append(", ".join([label, *terms]))
    return labels


def budget_caption(rows: list[dict]) -> str:
    """The budget terms every row of a planner shares, planner by planner (the legend names
    only the terms that tell rows apart)."""
    parts, varied = [], False
    for planner in dict.fromkeys(r["planner"] for r in rows):
        terms = [r["budget"].split(", ") for r in rows if r["planner"] == planner]
        shared = [t for t in terms[0] if all(t in ts for ts in terms)]
        varied |= any(len(ts) != len(shared) for ts in terms)
        parts.append(f"{planner}: {', '.join(shared) or 'varies by row'}")
    tail = "; other budget terms per row in the report's table" if varied else ""
    return "Budgets. " + "; ".join(parts) + tail


def _family(r: dict) -> str:
    model = strip_hash(r.get("model") or "")
    return r["planner"] if model.startswith("none") or not model else model.split(" ")[0]


def by_push_panels(rows: list[dict]) -> list[tuple[str, list[int]]]:
    """Title and row indices of each panel: one per (split, setting), a crowded one split by
    model family into panels of at most ``MAX_LINES`` lines."""
    out = []
    for key in dict.fromkeys((r["split"], r["setting"]) for r in rows):
        members = [i for i, r in enumerate(rows) if (r["split"], r["setting"]) == key]
        title = f"{key[1]} ({key[0]})"
        if len(members) <= MAX_LINES:
            out.append((title, members))
            continue
        parts = panels_of(members, lambda i: _family(rows[i]))
        for k, (families, part) in enumerate(parts):
            names = ", ".join(dict.fromkeys(families))
            out.append((f"{title}: {names} ({k + 1} of {len(parts)})", part))
    return out


def save_by_push_figure(rows: list[dict], path: str | Path, policies: list[dict] | None = None,
                        title: str = "Success after each push") -> None:  # fmt: skip
    """Success after each push: a line per row with its s.e. band, at most ``MAX_LINES`` a
    panel; the budgets the rows share as the caption."""
    import numpy as np

    plt = pyplot()
    labels = series_labels(rows, policies)
    panels = by_push_panels(rows)
    # one colour per label across panels where the labels fit the palette
    distinct = list(dict.fromkeys(labels))
    shared = len(distinct) <= MAX_LINES and all(
        len({labels[i] for i in members}) == len(members) for _, members in panels
    )
    cols = min(len(panels), 3)
    grid_rows = -(-len(panels) // cols)
    most = max(len(m) for _, m in panels)
    fig, axes = plt.subplots(grid_rows, cols, squeeze=False, sharey=True,
                             figsize=(4.2 * cols, (2.9 + 0.12 * most) * grid_rows),
                             layout="constrained")  # fmt: skip
    for ax, (panel_title, members) in zip(axes.flat, panels, strict=False):
        for k, i in enumerate(members):
            r = rows[i]
            style = series_style(distinct.index(labels[i]) if shared else k)
            mean = np.asarray(r["mean_success_by_push"], dtype=float)
            se = np.nan_to_num(np.asarray(r.get("se_success_by_push") or np.zeros_like(mean),
                                          dtype=float))  # fmt: skip
            push = np.arange(1, len(mean) + 1)
            ax.plot(push, mean, ms=3.5, lw=1.4, label=labels[i], **style)
            ax.fill_between(push, mean - se, mean + se, color=style["color"], alpha=0.12, lw=0)
        ax.set_title(panel_title)
        ax.set_xlabel("push")
        ax.set_ylim(0, 1.02)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16))
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("success (fraction in the goal)")
    fig.suptitle(f"{title}; bands: ± standard error over trials", fontsize=10)
    caption = textwrap.fill(budget_caption(rows), width=int(60 * cols))
    fig.supxlabel(caption, fontsize=6.5, ha="center")
    save_figure(fig, path)
