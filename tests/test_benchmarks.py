"""Fast checks of the benchmark plumbing (no fits, no compiles): the shared row metadata, the
JSON writer, failure reasons, and report.py rendering the docs/benchmarks.md section from a tiny fake file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import common  # noqa: E402
import report  # noqa: E402


def test_machine_has_the_fields_rows_need():
    m = common.machine()
    for key in ("cpu", "cores", "cores_usable", "python", "jax", "optimistix", "scipy", "backend", "git_commit"):
        assert key in m, key
    assert isinstance(m["cores"], int) and m["cores"] >= 1
    assert m["jax"]


def test_results_file_is_written_after_every_row(tmp_path):
    res = common.Results("fake", "quick", tmp_path / "fake.json", note="x")
    res.add({"a": 1.0, "nan": float("nan")})
    doc = json.loads((tmp_path / "fake.json").read_text())
    assert doc["benchmark"] == "fake" and doc["preset"] == "quick" and "machine" in doc
    row = doc["rows"][0]
    assert row["a"] == 1.0 and row["nan"] is None  # NaN stored as null: valid JSON
    assert row["machine"]["cores"] >= 1 and row["machine"]["jax"] and row["run_started"] == doc["started"]


def test_failure_reasons():
    ok = {"mean_angular_error_deg": 0.5}
    assert common.failure_reason(ok, ["l2:lm:40:successful"]) is None
    assert common.failure_reason({"mean_angular_error_deg": 7.0}, []) == "error>5deg"
    assert common.failure_reason({"mean_angular_error_deg": float("nan")}, []) == "nan"
    assert common.failure_reason(ok, ["l2:lm:3:nonlinear_divergence"]) == "divergence"


def _fake(tmp_path):
    results = tmp_path / "benchmarks" / "results"
    results.mkdir(parents=True)
    common.write_json(
        results / "speed_accuracy.json",
        {
            "benchmark": "speed_accuracy",
            "preset": "quick",
            "machine": {"cpu": "FakeCPU", "cores": 2, "jax": "0.0"},
            "rows": [
                {
                    "label": "lm point Lambert",
                    "size": 64,
                    "method": "lm",
                    "fit_s": 2.0,
                    "compile_s": 40.0,
                    "steps": 40,
                    "mean_angular_error_deg": 0.5,
                    "model_mean_angular_error_deg": 0.01,
                    "depth_rel_rmse": 1e-4,
                },
                {
                    "label": "scipy_trf point Lambert",
                    "size": 64,
                    "method": "lm",
                    "fit_s": 8.0,
                    "compile_s": 1.0,
                    "mean_angular_error_deg": 0.5,
                    "failed": None,
                },
                {"label": "lm point Lambert c2f", "size": 64, "skipped": "not built yet"},
            ],
        },
    )
    # a file report.py knows nothing about (the other helper's), with a chart
    (results / "point_vs_area.json").write_text(json.dumps({"rows": [{"model": "sphere", "err": 1.25, "n": 3}]}))
    (results / "point_vs_area.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    doc = tmp_path / "docs" / "benchmarks.md"
    doc.parent.mkdir()
    doc.write_text("# x\n\nintro\n\n## Known limitations\n\n- none\n")
    return results, doc


def test_report_renders_tables_and_keeps_the_rest_of_the_file(tmp_path):
    results, doc = _fake(tmp_path)
    assert report.main(["--doc", str(doc), "--results", str(results)]) == 0
    text = doc.read_text()
    assert text.startswith("# x\n\nintro\n\n")
    assert text.rstrip().endswith("- none")
    assert text.index(report.START) < text.index("## Known limitations")
    sec = text[text.index(report.START) : text.index(report.END)]
    assert "| lm point Lambert | 64 | 2 |" in sec
    assert "FakeCPU, 2 cores" in sec
    assert "scipy_trf / lm fit-time ratio 4.00" in sec
    assert "gap: not built yet" in sec
    assert "![point_vs_area](../benchmarks/results/point_vs_area.png)" in sec
    assert "| model | err | n |" in sec and "| sphere | 1.25 | 3 |" in sec
    # rerunning replaces the section, nothing else
    assert report.main(["--doc", str(doc), "--results", str(results)]) == 0
    assert doc.read_text() == text


def test_report_writes_docs_benchmarks_md_by_default():
    assert report.DEFAULT_DOC == BENCH.parent / "docs" / "benchmarks.md"
    text = report.DEFAULT_DOC.read_text()
    assert text.index(report.START) < text.index(report.END)


@pytest.mark.parametrize(
    "value,spec,out",
    [
        (None, ".3g", "–"),
        (float("nan"), ".3g", "–"),
        (3, "d", "3"),
        ("a|b", "s", "a\\|b"),
        (0.000123, ".2e", "1.23e-04"),
    ],
)
def test_format(value, spec, out):
    assert report._fmt(value, spec) == out


def test_speed_accuracy_skips_a_method_whose_smaller_row_predicts_more_than_the_budget():
    import speed_accuracy

    assert speed_accuracy.over_budget(None, 128, 300.0) is None  # first size: always run
    assert speed_accuracy.over_budget((64, 60.0), 128, 300.0) is None  # 240 s expected
    why = speed_accuracy.over_budget((128, 80.0), 256, 300.0)  # 320 s expected
    assert why is not None and "128² row took 80 s" in why and "≥ 320 s" in why
    assert speed_accuracy.over_budget((128, 80.0), 256, 0.0) is None  # no budget
