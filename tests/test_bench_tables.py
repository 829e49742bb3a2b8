"""The README's timing tables are generated from docs/bench/*.json, and nothing else."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from app.cli import main
from novaplan_core.bench.sweep import growth
from novaplan_core.bench.tables import SECTIONS, fmt_s, generate, rewrite_readme, sections_in
from novaplan_core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BENCH = ROOT / "docs" / "bench"


def test_the_readme_tables_are_what_the_bench_jsons_generate() -> None:
    names = sections_in(README.read_text(encoding="utf-8"))
    assert sorted(names) == sorted(SECTIONS)  # every generator has its section, each once
    assert rewrite_readme(README, BENCH, check=True) == [], "run `novaplan bench tables` after changing docs/bench/"


def test_every_bench_json_in_docs_records_its_machine() -> None:
    for sec in SECTIONS.values():
        data = json.loads((BENCH / sec.json_name).read_text(encoding="utf-8"))
        m = data["machine"]
        assert m["cpu_model"] and m["logical_cores"] >= 1
        assert m["under_load"] == (m["load_average"][0] > 1.5)


def test_a_changed_number_is_caught_and_rewritten(tmp_path: Path) -> None:
    bench = tmp_path / "bench"
    shutil.copytree(BENCH, bench)
    readme = tmp_path / "README.md"
    readme.write_text(README.read_text(encoding="utf-8"), encoding="utf-8")
    step = json.loads((bench / "step.json").read_text())
    step["median_s"]["total"] = 123.4
    (bench / "step.json").write_text(json.dumps(step))
    assert rewrite_readme(readme, bench, check=True) == ["step"]
    assert "123.4 s" not in readme.read_text()  # --check writes nothing
    assert main(["bench", "tables", "--check", "--readme", str(readme), "--bench-dir", str(bench)]) == 1
    assert main(["bench", "tables", "--readme", str(readme), "--bench-dir", str(bench)]) == 0
    assert "**123.4 s**" in readme.read_text()
    assert rewrite_readme(readme, bench, check=True) == []
    # a hand edit inside a section is caught too
    text = readme.read_text().replace("**123.4 s**", "**9.9 s**")
    readme.write_text(text)
    assert rewrite_readme(readme, bench, check=True) == ["step"]


def test_text_outside_the_markers_is_kept_and_unknown_sections_are_refused(tmp_path: Path) -> None:
    text = "intro 1.0 s\n<!-- bench:step -->\nold\n<!-- /bench:step -->\noutro\n"
    new, changed = generate(text, BENCH)
    assert changed == ["step"]
    assert new.startswith("intro 1.0 s\n<!-- bench:step -->\n| stage |") and new.endswith("<!-- /bench:step -->\noutro\n")
    with pytest.raises(ConfigError, match="bench:nope"):
        generate("<!-- bench:nope -->\nx\n<!-- /bench:nope -->\n", BENCH)


def test_times_are_formatted_in_their_unit() -> None:
    assert [fmt_s(x) for x in (0.0021, 0.045, 0.16, 2.153, 31.39)] == ["2.1 ms", "45 ms", "0.16 s", "2.15 s", "31.4 s"]


def test_sweep_growth_names_the_worst_stage() -> None:
    def point(flow: float, other: float) -> dict[str, float]:
        stages = {"depth_calibration": other, "segmentation": other, "object_flow": flow, "grasp_choice": other,
                  "ground_path": other, "trajectory": other}
        return {**stages, "total": sum(stages.values())}

    base = point(1.0, 0.1)
    points = {
        "frames": {"41": base, "81": point(2.0, 0.1), "121": point(4.0, 0.1)},
        "resolution": {"320x240": point(0.5, 0.1), "640x480": base, "1280x720": point(3.0, 0.2)},
        "rollouts": {"4": base, "8": point(2.0, 0.1), "16": point(4.0, 0.1)},
    }
    g = growth(points)
    assert g["frames"]["worst_stage"] == "object_flow" and g["frames"]["stage_growth"]["object_flow"] == 4.0
    assert g["frames"]["seconds_added"]["object_flow"] == 3.0 and g["frames"]["steepest_stage"] == "object_flow"
    # at 1280x720 every small stage doubles (2x) but object flow adds the most seconds (3x)
    assert g["resolution"]["worst_stage"] == "object_flow" and g["resolution"]["steepest_stage"] == "object_flow"
    assert g["frames"]["factor_growth"] == pytest.approx(2.95)
    assert g["resolution"]["from"] == "640x480" and g["resolution"]["to"] == "1280x720"
    assert g["resolution"]["factor_growth"] == 3.0
    assert g["resolution"]["stage_growth"]["depth_calibration"] == 2.0
    assert g["rollouts"]["stage_growth"]["total"] == pytest.approx((4.0 + 0.5) / 1.5, abs=0.01)
