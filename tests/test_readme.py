"""The README's figures of `phantomgen run` are the committed record's, not typed by hand."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench_run():
    sys.path.insert(0, str(ROOT / "benchmarks"))  # run.py imports its sibling _env
    try:
        spec = importlib.util.spec_from_file_location("bench_run", ROOT / "benchmarks" / "run.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return mod


def test_readme_figures_match_the_run_record():
    bench = _bench_run()
    record = json.loads((ROOT / "benchmarks" / "results" / "run.json").read_text(encoding="utf-8"))
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    start, end = readme.index(bench.BLOCK[0]), readme.index(bench.BLOCK[1]) + len(bench.BLOCK[1])
    assert readme[start:end] == bench.readme_block(record)
    fe = record["cases"]["fe"]
    assert fe["compression_model"] == "fe" and fe["path_length_views"] == 26
    assert fe["checks"]["failed"] == []
    assert record["command"] and "excluded" in record
