"""experiments/bench_render.py --quick runs and reports what it promises (not timed)."""

import json
import os
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, os.pardir, "experiments", "bench_render.py")


@pytest.mark.slow
def test_bench_render_quick_reports_paired_rounds_and_stages(tmp_path):
    name = f"test_quick_{os.getpid()}"
    env = dict(os.environ, PYTHONPATH=os.path.join(HERE, os.pardir))
    p = subprocess.run([sys.executable, SCRIPT, "--quick", "--no-gl", "--results", name],
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = os.path.join(HERE, os.pardir, "experiments", "out", "bench_render", f"{name}.json")
    with open(out) as f:
        res = json.load(f)
    os.remove(out)
    os.remove(out[:-5] + ".md")
    assert res["rounds"] >= 5
    assert [r["triangles"] for r in res["sizes"]] == [80, 320]
    for row in res["sizes"]:
        assert len(row["rounds"]) == res["rounds"]
        assert all(rnd["phongfit"]["median_ms"] > 0 for rnd in row["rounds"])
        pf_ = row["phongfit"]
        assert pf_["min"] <= pf_["median"] <= pf_["max"]
        st = row["stages"]
        assert set(st["stage_ms"]) == {"visibility", "gather", "shading", "compose", "copy"}
        assert st["pixels"] == 64 * 64 and 0 < st["covered"] < st["pixels"] and st["candidates"] >= st["covered"]
        assert all(row["floors"][s]["floor_ms"] > 0 for s in ("visibility", "gather", "shading", "compose"))
    assert res["floor"]["bandwidth_GBs"] > 0 and res["floor"]["flops_elementwise_G"] > 0
