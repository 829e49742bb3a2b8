"""The README's timing tables, generated from the benchmark JSONs kept under ``docs/bench/``.

A generated section sits between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->`` in the
README; ``novaplan bench tables`` rewrites every such section from ``docs/bench/<file>.json``
(``SECTIONS`` names the file and the table of each NAME), and ``--check`` only reports the
sections that differ (exit 1), which a fast test runs so a hand edit, or a JSON replaced without
regenerating, fails. No timing is typed by hand: re-run the benchmark, write its JSON to
``docs/bench/``, run ``novaplan bench tables``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from novaplan_core.errors import ConfigError

MARKER = re.compile(r"(<!-- bench:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /bench:(?P=name) -->)", re.S)
"""A generated section: its opening marker line, the generated text, its closing marker."""
DOCS_BENCH = "docs/bench"
"""Where the repository keeps the benchmark JSONs (the tables name their source by this path)."""


def fmt_s(seconds: float | None) -> str:
    """A time for a table: milliseconds below 0.1 s, else seconds, three significant figures at most."""
    if seconds is None:
        return "n/a"
    if seconds < 0.01:
        return f"{seconds * 1e3:.1f} ms"
    if seconds < 0.1:
        return f"{seconds * 1e3:.0f} ms"
    if seconds < 10:
        return f"{seconds:.2f} s"
    return f"{seconds:.1f} s"


def fmt_ratio(x: float | None) -> str:
    """A same-run ratio: whole numbers from 10, else two decimals."""
    if x is None:
        return "n/a"
    return f"{x:.0f}×" if x >= 10 else f"{x:.2f}×"


def machine_line(data: dict, source: str) -> str:
    """The sentence under a table saying where and how it was measured."""
    m = data.get("machine") or {}
    if not m:
        return f"(`{source}`; no machine record)"
    load = m.get("load_average")
    under = " — measured under load, so absolute times are inflated" if m.get("under_load") else ""
    load_txt = f", load average {load[0]:.2f} at the start" if load else ""
    code = data.get("code") or {}
    head = f", code at {code['head']}" if code.get("head") else ""
    return (f"(`{source}`: {m.get('cpu_model')}, {m.get('logical_cores')} logical cores, Python {m.get('python')}"
            f"{load_txt}{head}{under}.)")


def core_table(data: dict, source: str) -> str:
    """``bench core``: stage, median, same-run reference."""
    med = data["median_s"]
    ref = data.get("reference", {})
    fit = data.get("depth_fit", {})
    grasp = data.get("grasp_inputs", {})
    targets = data.get("targets", {})
    ransac = data.get("ratios", {}).get("sklearn_ransac_over_ours")
    kabsch = data.get("ratios", {}).get("scipy_align_vectors_over_ours_kabsch")
    same = "identical inlier set" if fit.get("inlier_sets_equal") else \
        f"inlier agreement {fit.get('inlier_agreement', 0):.4f}"
    rows = [
        ("stage", "median", "reference"),
        (f"depth calibration ({fit.get('pixels', 0) / 1e3:.0f}k pixels)", fmt_s(med["depth_calibration"]),
         f"scikit-learn RANSACRegressor, all {fit.get('sklearn', {}).get('trials')} trials: {fmt_s(ref.get('sklearn_ransac'))} (≈ {fmt_ratio(ransac)} slower), {same}"),
        ("segmentation (palette masks)", fmt_s(med["segmentation"]), ""),
        (f"object flow ({data.get('frames')} frames)", fmt_s(med["object_flow"]), ""),
        ("Kabsch on all frame pairs", fmt_s(med["kabsch_per_frame_pairs"]),
         f"per-frame `Rotation.align_vectors`: {fmt_s(ref.get('scipy_align_vectors'))} ({fmt_ratio(kabsch)})"),
        (f"grasp proposal, {grasp.get('candidates')} candidates", fmt_s(med["grasp_proposal"]), ""),
        (f"grasp selection, {grasp.get('candidates')} × {grasp.get('scene_points', 0) / 1e3:.0f}k points",
         fmt_s(med["grasp_selection"]), f"target ≤ {targets.get('grasp_selection_s')} s"),
        ("hand calibration", fmt_s(med["hand_calibration"]), ""),
        ("grounding total (depth, masks, flow, grasps + selection, EE path, IK)", fmt_s(med["grounding_total"]),
         f"target ≤ {targets.get('grounding_total_s')} s"),
    ]
    return _table(rows) + "\n" + machine_line(data, source) + "\n"


STEP_LABELS = {"generate": "generate (imagine the rollouts)", "score": "score (calibrate, track, rank)",
               "regenerate": "re-imagine the chosen rollout", "ground": "ground (depth, flow, grasp, EE path)",
               "plan": "plan (IK, timed trajectory, safety check)", "execute": "execute (headless physics)",
               "verify": "verify"}
"""Row labels of the step table, by ``bench step`` stage."""


def step_table(data: dict, source: str) -> str:
    """``bench step``: stage medians, total, render floor and their ratio."""
    med = data["median_s"]
    total = med["total"]
    rows = [("stage", "median", "share of total")]
    for name, label in STEP_LABELS.items():
        rows.append((label, fmt_s(med[name]), f"{100 * med[name] / total:.0f} %"))
    rows.append(("**total** (observation to step done)", f"**{fmt_s(total)}**", "100 %"))
    rows.append((f"render floor: {data['rollouts']} × {data['frames']} frames at {data['image'][0]}×{data['image'][1]}, "
                 "nothing else", fmt_s(data["render_floor_s"]), ""))
    target = data.get("target", {}).get("total_over_render_floor")
    rows.append(("total / render floor", fmt_ratio(data["total_over_render_floor"]), f"target ≤ {target}×"))
    return (_table(rows) + "\n" + f"Medians over {data['repeats']} repeats. " + machine_line(data, source) + "\n")


def sweep_table(data: dict, source: str) -> str:
    """``bench core --sweep``: the total per sweep point and each factor's worst-growing stage."""
    stages = data["stages"]
    rows = [("factor", "value", "grounding total", *stages)]
    for factor, points in data["sweep"].items():
        for label, point in points.items():
            med = point["median_s"]
            rows.append((factor, label, fmt_s(med["total"]), *(fmt_s(med[s]) for s in stages)))
    grown = [("factor", "from → to", "factor grows", "total grows", "adds most (seconds, growth)",
              "steepest stage ≥ 5 % of total")]
    for factor, g in data["growth"].items():
        worst, steep = g["worst_stage"], g["steepest_stage"]
        grown.append((factor, f"{g['from']} → {g['to']}", f"{g['factor_growth']}×", f"{g['stage_growth']['total']}×",
                      f"{worst} (+{fmt_s(g['seconds_added'][worst])}, {g['stage_growth'][worst]}×)",
                      f"{steep} ({g['stage_growth'][steep]}×)"))
    return (_table(rows) + "\n" + _table(grown) + "\n"
            + f"Medians over {data['repeats']} passes; plot: `{data.get('figure')}`. " + machine_line(data, source) + "\n")


def world_table(data: dict, source: str) -> str:
    """``bench world``: simulated video generation time at both sizes (the precision is in its own prose)."""
    targets = data.get("targets", {})
    rows = [("simulated video model, default failure mix", "median", "target")]
    for w, h in ((320, 240), (640, 480)):
        key = f"rollouts_8x41_{w}x{h}_s"
        rows.append((f"{data.get('rollouts_per_group', 8)} rollouts × {data.get('frames', 41)} frames at {w}×{h}",
                     fmt_s(data[key]), f"≤ {targets.get(key)} s" if key in targets else ""))
    return (_table(rows) + "\n" + f"Medians over {data['repeats']} repeats. " + machine_line(data, source) + "\n")


def reliability_table(data: dict, source: str) -> str:
    """``bench reliability``: each part's count in that run against its target."""
    det = data.get("details", {})
    api, kills, estop = det.get("api", {}), det.get("kills", {}), det.get("estop", {})
    met = data.get("targets_met", {})
    schema, live = api.get("schemathesis", {}), api.get("live", {})
    episodes = kills.get("episodes") or []
    ended = len(kills.get("ended_before_kill") or [])
    finished = sum(bool(e.get("resumed_to_end")) for e in episodes)

    def ok(name: str) -> str:
        return "met" if met.get(name) else "**not met**"

    rows = [
        ("part", "counted in this run", "target", "target met"),
        ("corrupted trajectories refused by the safety check",
         f"{data['trajectories_refused']}/{data['trajectories_corrupted']}", "all", ok("trajectories")),
        ("fuzzed API requests answered 5xx (schemathesis over the schema + generated against a live server)",
         f"{data['api_5xx']} of {data['api_requests']} ({schema.get('api_requests', '?')} + {live.get('api_requests', '?')})",
         "0 of ≥ 2000", ok("api")),
        ("`kill -9` at random moments: run readable in `export-rrd` and Replay after each",
         f"{data['runs_readable']}/{data['kills']} ({len(episodes)} episode(s); {ended} ended before a kill came; "
         f"{finished}/{len(episodes)} resumed to their end)", f"{data.get('config', {}).get('kills', 10)}/"
         f"{data.get('config', {}).get('kills', 10)}", ok("kills")),
        ("E-STOP through the API during a paced motion → hold commanded",
         f"median {estop.get('estop_to_hold_ms')} ms (max {estop.get('estop_max_ms')} ms, "
         f"{len(estop.get('estop_trials_ms', []))} presses)", f"≤ {estop.get('estop_target_ms')} ms", ok("estop")),
    ]
    return (_table(rows) + "\n" + f"Whole run {data.get('wall_s', 0) / 60:.1f} min. " + machine_line(data, source)
            + "\n")


@dataclass(frozen=True)
class Section:
    """One generated README section."""

    json_name: str
    """File name under ``docs/bench/``."""
    render: Callable[[dict, str], str]
    """(benchmark JSON, its repository path) -> the section's Markdown."""


SECTIONS: dict[str, Section] = {
    "core": Section("core.json", core_table),
    "step": Section("step.json", step_table),
    "sweep": Section("core_sweep.json", sweep_table),
    "reliability": Section("reliability.json", reliability_table),
}
"""README section NAME -> where its numbers come from and how they are drawn."""


def _table(rows: Sequence[Sequence[str]]) -> str:
    head, *body = rows
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines) + "\n"


def generate(readme: str, bench_dir: Path) -> tuple[str, list[str]]:
    """(the README with every known marked section regenerated, the names of sections that changed).

    Raises:
        ConfigError: a marked section's NAME is not in ``SECTIONS``, or its JSON is missing or not JSON.
    """
    changed: list[str] = []

    def replace(m: re.Match) -> str:
        name = m.group("name")
        if name not in SECTIONS:
            raise ConfigError(f"README section <!-- bench:{name} --> has no generator; known: {sorted(SECTIONS)}")
        sec = SECTIONS[name]
        path = bench_dir / sec.json_name
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"README section {name!r} needs {path}: {exc}") from exc
        body = sec.render(data, f"{DOCS_BENCH}/{sec.json_name}")  # named where the repository keeps it
        if body != m.group("body"):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return MARKER.sub(replace, readme), changed


def rewrite_readme(readme_path: Path, bench_dir: Path, *, check: bool = False) -> list[str]:
    """Regenerate the README's marked sections in place (atomically); with ``check``, only report.

    Returns:
        The names of the sections that differ(ed) from what the JSONs generate.
    """
    text = readme_path.read_text(encoding="utf-8")
    new, changed = generate(text, bench_dir)
    if changed and not check:
        fd, tmp = tempfile.mkstemp(dir=readme_path.parent, prefix=".README.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new)
        os.chmod(tmp, 0o644)
        os.replace(tmp, readme_path)
    return changed


def sections_in(readme: str) -> list[str]:
    """The names of the README's marked sections, in order."""
    return [m.group("name") for m in MARKER.finditer(readme)]


__all__ = ["SECTIONS", "Section", "fmt_s", "generate", "rewrite_readme", "sections_in"]
