"""Many fits: a stacked (mapped, vmapped, sharded) or Dask fit is the one-at-a-time
fit, a bad job is one error line while the others finish, and a results file
survives SIGKILL: a rerun loses no job and writes none twice."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from _dask_logs import without_shutdown_noise

import phongfit as pf
from phongfit import _cli
from phongfit.batch import fit_many
from phongfit.batch._jobs import load_job, read_jobs

SIZE = 24
START = {"rho_a": 0.2, "rho_d": [0.5, 0.5, 0.5], "rho_s": 0.5, "shininess": 20.0}


def _require_distributed():
    """Skip without Dask's distributed, except under `make test` (PHONGFIT_REQUIRE_DASK=1:
    the set-up installs it, so a missing one fails there)."""
    if os.environ.get("PHONGFIT_REQUIRE_DASK"):
        import distributed  # noqa: F401
    else:
        pytest.importorskip("distributed")


def _job_scene(rng, size=SIZE):
    kind = rng.choice(["point", "directional"])
    light = {"type": str(kind), "L_a": [0.2, 0.2, 0.2], "L_d": list(rng.uniform(0.5, 1, 3)), "L_s": [0.8, 0.8, 0.8]}
    if kind == "point":
        light["position"] = [float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)), 3.0]
    else:
        light["direction"] = [float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)), -1.0]
    return pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 2}, camera={"width": size, "height": size},
                            material=START, lights=[light])


def _truth(rng):
    return {"rho_a": float(rng.uniform(0.05, 0.4)), "rho_d": [float(x) for x in rng.uniform(0.2, 0.9, 3)],
            "rho_s": float(rng.uniform(0.2, 0.8)), "shininess": float(rng.uniform(5, 80))}


def memory_jobs(n, seed=0):
    """n jobs of in-memory scenes and exact float64 targets, and their materials."""
    rng = np.random.default_rng(seed)
    jobs, truths = [], {}
    for i in range(n):
        scene, truth = _job_scene(rng), _truth(rng)
        jobs.append({"id": f"job{i}", "scene": scene, "target": np.asarray(pf.render(scene.replace(material=truth)))})
        truths[f"job{i}"] = truth
    return jobs, truths


def write_jobs(folder, n, seed=0, extra=()):
    """n jobs as files (scene JSON, .npy target) and a jobs.jsonl; `extra` lines appended."""
    jobs, truths = memory_jobs(n, seed)
    lines = []
    for job in jobs:
        name = job["id"]
        (folder / f"{name}.json").write_text(json.dumps(job["scene"].to_dict()))
        np.save(folder / f"{name}.npy", job["target"])
        lines.append({"id": name, "scene": f"{name}.json", "target": f"{name}.npy"})
    lines += list(extra)
    (folder / "jobs.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    return folder / "jobs.jsonl", jobs, truths


def assert_same_fit(line, result, rel=1e-6):
    """A result line equals a `pf.fit` result within the fit's tolerance (float64:
    steps of 1e-8 in log s; 1e-6 relative leaves room for rounding)."""
    assert "error" not in line, line
    assert line["converged"] == result.converged
    for k, want in result.material.items():
        np.testing.assert_allclose(line["material"][k], want, rtol=rel, atol=1e-12, err_msg=k)
    assert line["rmse"] == pytest.approx(result.rmse, rel=1e-6, abs=1e-12)


@pytest.fixture(scope="module")
def five():
    jobs, truths = memory_jobs(5)
    ref = {job["id"]: pf.fit(job["scene"], job["target"]) for job in jobs}
    return jobs, truths, ref


@pytest.mark.parametrize("mode", ["map", "vmap"])
def test_stacked_fits_equal_one_at_a_time(five, mode):
    """Five jobs of one static shape (point and directional lights: one stack) give
    what `pf.fit` gives each, and recover the materials they were rendered with."""
    jobs, truths, ref = five
    lines = fit_many(jobs, workers=0, batch_size=8, mode=mode)
    assert [line["id"] for line in lines] == [job["id"] for job in jobs]
    for line in lines:
        assert line["batch"] == {"size": 5, "devices": 1, "mode": mode}
        assert_same_fit(line, ref[line["id"]], rel=1e-12 if mode == "map" else 1e-6)
        truth = truths[line["id"]]
        for k in truth:
            np.testing.assert_allclose(line["material"][k], truth[k], rtol=1e-6)


def test_shared_rasterization_equals_each_scene_alone():
    """Scenes that differ only in their lights get, from one program per light type,
    the factors each gets alone; a scene with another camera is prepared alone."""
    from phongfit.fit._batch import geometry_key, shared_factors
    from phongfit.fit._model import point_factors

    rng = np.random.default_rng(5)
    base = _job_scene(rng)
    lights = [_job_scene(rng).lights[0] for _ in range(5)]
    attenuated = pf.PointLight(position=np.array([1.0, 2.0, 3.0]), L_a=np.zeros(3), L_d=np.ones(3), L_s=np.ones(3),
                               attenuation=np.array([1.0, 0.2, 0.1]))
    scenes = [base.replace(lights=lights[:2]), base.replace(lights=[lights[2]]),
              base.replace(lights=[attenuated, *lights[3:]]), base.replace(lights=lights[:1])]
    other = base.replace(camera={**base.to_dict()["camera"], "eye": [0.5, 0.5, 4.0]})
    scenes.append(other.replace(lights=lights[:2]))
    assert len({geometry_key(sc, np.float64) for sc in scenes}) == 2
    for sc, got in zip(scenes, shared_factors(scenes, np.float64)):
        want = point_factors(sc, np.float64)
        assert got[0].shape == (len(sc.lights), SIZE * SIZE)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-13)


def test_stack_sizes_are_padded_to_few_programs():
    from phongfit.fit._batch import padded_size

    assert [padded_size(n) for n in (1, 2, 3, 5, 8, 9, 32)] == [1, 2, 4, 8, 8, 16, 32]
    assert [padded_size(n, 2) for n in (1, 3)] == [2, 4]
    assert padded_size(5, 3) == 9


def test_bad_jobs_give_one_error_line_each_and_the_others_finish(tmp_path, capsys):
    bad = [
        {"id": "no-scene", "scene": "missing.json", "target": "job0.npy"},
        {"id": "small-target", "scene": "job0.json", "target": "small.npy"},
        {"id": "bad-free", "scene": "job0.json", "target": "job0.npy", "free": ["rho_q"]},
        {"id": "typo", "scene": "job0.json", "target": "job0.npy", "solvr": "lm"},
        {"id": "photo", "photometric_stereo": "folder", "images": [0]},
        {"id": "bad-saturation", "scene": "job0.json", "target": "job0.npy", "saturation": "high"},
    ]
    path, jobs, truths = write_jobs(tmp_path, 3, extra=bad)
    np.save(tmp_path / "small.npy", np.zeros((4, 4, 3)))
    out = tmp_path / "results.jsonl"
    code = _cli.main(["fit-many", str(path), "--out", str(out), "--workers", "0"])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert stderr == ""  # no progress bar: stderr is not a terminal
    assert "9 results (3 fitted, 6 errors" in stdout
    lines = [json.loads(t) for t in out.read_text().splitlines()]
    by_id = {line["id"]: line for line in lines}
    assert len(lines) == len(by_id) == 9
    errors = {k: v["error"] for k, v in by_id.items() if "error" in v}
    assert sorted(errors) == sorted(b["id"] for b in bad)
    assert "missing.json" in errors["no-scene"] and "no such file" in errors["no-scene"]
    assert "small.npy is 4x4 pixels" in errors["small-target"]
    assert "rho_q" in errors["bad-free"]
    assert "unknown key 'solvr'" in errors["typo"]
    assert "photometric-stereo jobs are not supported yet" in errors["photo"]
    assert errors["bad-saturation"].startswith("saturation: expected a finite number > 0")
    assert not any(e.startswith("unexpected") for e in errors.values())
    for name, truth in truths.items():
        for k in truth:
            np.testing.assert_allclose(by_id[name]["material"][k], truth[k], rtol=1e-6)


@pytest.mark.parametrize(
    "lines, words",
    [
        (['{"id": 1, "scene": "a"}', '{"id": 1, "scene": "b"}'], "line 2: id 1 is repeated (line 1)"),
        (['{"scene": "a"}'], "line 1: the job has no \"id\""),
        (["not json"], "line 1: not valid JSON"),
        (['[1, 2]'], "line 1: a job must be a JSON object"),
        (['{"id": 1.5}'], "\"id\" must be a string or an integer"),
    ],
)
def test_a_bad_job_file_exits_2_and_writes_nothing(tmp_path, capsys, lines, words):
    (tmp_path / "jobs.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp_path / "results.jsonl"
    code = _cli.main(["fit-many", str(tmp_path / "jobs.jsonl"), "--out", str(out), "--workers", "0"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.count("\n") == 1 and words in err, err
    assert not out.exists()


def test_rerun_skips_done_ids_and_drops_a_cut_line(tmp_path, five):
    jobs, _, ref = five
    out = tmp_path / "results.jsonl"
    first = fit_many(jobs[:2], out=out, workers=0)
    text = out.read_text()
    assert text.count("\n") == 2
    # A crash inside a write would leave at most a line cut short: it is not a result.
    out.write_text(text + '{"id": "job2", "mater')
    lines = fit_many(jobs, out=out, workers=0)
    written = [json.loads(t) for t in out.read_text().splitlines()]
    assert [w["id"] for w in written] == ["job0", "job1", "job2", "job3", "job4"]
    assert written[:2] == first  # kept, not fitted again
    assert [line["id"] for line in lines] == [job["id"] for job in jobs]
    for line in lines:
        assert_same_fit(line, ref[line["id"]])
    again = fit_many(jobs, out=out, workers=0)  # nothing left to do
    assert again == lines and out.read_text().count("\n") == 5


def test_results_file_that_is_not_ours_is_refused(tmp_path, five, capsys):
    jobs, _, _ = five
    (tmp_path / "r.jsonl").write_text("hello\n")
    with pytest.raises(pf.batch.ResultsFileError, match="line 1 is not JSON"):
        fit_many(jobs[:1], out=tmp_path / "r.jsonl", workers=0)


def test_progress_bar_shows_rate_and_time_left(five, capsys):
    jobs, _, _ = five
    fit_many(jobs[:2], workers=0, progress=True)
    err = capsys.readouterr().err
    assert "fit-many" in err and "2/2" in err and "fits/s" in err and "left" in err


def test_import_phongfit_does_not_import_dask():
    code = "import sys, phongfit; print(any(m in sys.modules for m in ('dask', 'distributed', 'rich')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _env(**extra):
    env = dict(os.environ)
    env.update(JAX_ENABLE_X64="1", JAX_NUMPY_DTYPE_PROMOTION="strict", **extra)
    return env


SHARDED = r"""
import json, sys
import jax
sys.path.insert(0, sys.argv[1])
from test_batch import memory_jobs
import phongfit as pf
jobs, _ = memory_jobs(3)
ref = [pf.fit(j["scene"], j["target"]) for j in jobs]
out = {}
for mode in ("map", "vmap"):
    lines = pf.fit_many(jobs, workers=0, mode=mode)
    out[mode] = {
        "devices": [line["batch"]["devices"] for line in lines],
        "diff": max(abs(l["material"][k] - r.material[k]) / abs(r.material[k])
                    for l, r in zip(lines, ref) for k in ("rho_a", "rho_s", "shininess")),
    }
print(json.dumps({"n": jax.device_count(), **out}))
"""


@pytest.mark.slow
def test_sharded_across_two_host_devices():
    """With two (forced) host devices, a stack of 3 fits is padded to 4 and split
    two ways; each result is still the one-at-a-time fit's."""
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run([sys.executable, "-c", SHARDED, os.path.dirname(__file__)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["n"] == 2
    for mode in ("map", "vmap"):
        assert got[mode]["devices"] == [2, 2, 2]
        assert got[mode]["diff"] <= 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["local", "dask"])
def test_kill_and_resume(tmp_path, executor):
    """SIGKILL to the whole run (workers too) once some results are written, then the
    same command again: every job appears exactly once, each equal to `pf.fit`'s."""
    if executor == "dask":
        _require_distributed()
    n = 12
    path, jobs, _ = write_jobs(tmp_path, n, seed=3)
    out = tmp_path / "results.jsonl"
    cmd = [sys.executable, "-m", "phongfit", "fit-many", str(path), "--out", str(out), "--executor", executor,
           "--workers", "1", "--batch-size", "1"]
    log = tmp_path / "stderr.txt"
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and out.read_bytes().count(b"\n") >= 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed: " + log.read_text()[-2000:]
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    killed = out.read_bytes()
    done_before = killed.count(b"\n")
    assert 2 <= done_before < n
    rerun = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    text = out.read_text()
    assert text.startswith(killed[: killed.rfind(b"\n") + 1].decode())  # the lines before stay as they were
    ids = [json.loads(t)["id"] for t in text.splitlines()]
    assert sorted(ids) == sorted(job["id"] for job in jobs)  # none lost, none twice
    by_id = {json.loads(t)["id"]: json.loads(t) for t in text.splitlines()}
    for job in read_jobs(path):  # the same inputs, as `phongfit fit` loads them (a float32 .npy target)
        scene, target, kwargs = load_job(job)
        assert_same_fit(by_id[job["id"]], pf.fit(scene, target, **kwargs))


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line(tmp_path):
    _require_distributed()
    path, _, _ = write_jobs(tmp_path, 1)
    env = _env(PHONGFIT_DASK_CONNECT_TIMEOUT="2s")
    proc = subprocess.run([sys.executable, "-m", "phongfit", "fit-many", str(path), "--out", str(tmp_path / "r.jsonl"),
                           "--executor", "dask", "--scheduler", "tcp://127.0.0.1:9"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in proc.stderr



def test_a_worker_loads_programs_from_the_persistent_cache(tmp_path):
    """A worker process turns the compilation cache on (the lazy package does so only
    on a public name's first use, which a worker never makes)."""
    code = ("import jax; from phongfit.batch._run import run_chunk, current_config; "
            "run_chunk([], current_config(4, None)); print(jax.config.jax_compilation_cache_dir)")
    env = dict(os.environ, PHONGFIT_CACHE_DIR=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == str(tmp_path / "cache" / "xla")  # JAX's own entries, in a subfolder


PLAIN_SCRIPT = '''\
# A research script as people write them: no `if __name__ == "__main__":`.
import json
import sys

import numpy as np

import phongfit as pf

jobs = []
for i, x in enumerate((-0.4, 0.0, 0.4)):
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 2}, camera={"width": 24, "height": 24},
                             lights=[{"type": "directional", "direction": [x, -0.3, -1.0], "L_a": [0.2, 0.2, 0.2],
                                      "L_d": [0.9, 0.8, 0.7], "L_s": [0.8, 0.8, 0.8]}])
    truth = {"rho_a": 0.3, "rho_d": 0.6, "rho_s": 0.4, "shininess": 25.0 + 10 * i}
    jobs.append({"id": i, "scene": scene, "target": np.asarray(pf.render(scene.replace(material=truth)))})
lines = pf.fit_many(jobs)
loop = [pf.fit(job["scene"], job["target"]) for job in jobs]
json.dump({"lines": lines, "loop": [r.to_dict()["material"] for r in loop]}, sys.stdout)
'''


def test_fit_many_at_the_top_level_of_a_plain_script(tmp_path):
    """The default executor runs in the calling process: a script that calls
    `pf.fit_many(jobs)` at module level, run as `python script.py`, works (worker
    processes would re-import it and die) and gives `pf.fit`'s results."""
    script = tmp_path / "script.py"
    script.write_text(PLAIN_SCRIPT)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, cwd=tmp_path,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert [line["id"] for line in out["lines"]] == [0, 1, 2]
    for line, want in zip(out["lines"], out["loop"]):
        assert "error" not in line, line
        for k, v in want.items():
            np.testing.assert_allclose(line["material"][k], v, rtol=1e-5)
        assert line["material"]["shininess"] == pytest.approx(25.0 + 10 * line["id"], rel=1e-3)


def test_inline_takes_no_workers(tmp_path):
    jobs, _ = memory_jobs(1)
    with pytest.raises(ValueError, match=r"workers=2 asks for worker processes: pass executor='local'"):
        fit_many(jobs, workers=2)
    path, _, _ = write_jobs(tmp_path, 1)
    assert _cli.main(["fit-many", str(path), "--out", str(tmp_path / "r.jsonl"), "--workers", "2"]) == 2
    assert not (tmp_path / "r.jsonl").exists()


def test_no_import_circle_between_executors_and_run():
    import ast

    folder = os.path.join(os.path.dirname(pf.__file__), "batch")
    imports = {}
    for name in ("_executors", "_run", "_errors"):
        with open(os.path.join(folder, name + ".py")) as f:
            tree = ast.parse(f.read())
        imports[name] = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1}
    assert "_run" in imports["_executors"] and "_executors" not in imports["_run"]


UNGUARDED_EXECUTORS = '''\
# A research script without `if __name__ == "__main__":` that names every executor.
import json
import sys

import numpy as np

import phongfit as pf

jobs = []
for i, x in enumerate((-0.4, 0.4)):
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 1}, camera={"width": 16, "height": 16},
                             lights=[{"type": "directional", "direction": [x, -0.3, -1.0], "L_a": [0.2, 0.2, 0.2],
                                      "L_d": [0.9, 0.8, 0.7], "L_s": [0.8, 0.8, 0.8]}])
    truth = {"rho_a": 0.3, "rho_d": 0.6, "rho_s": 0.4, "shininess": 25.0 + 10 * i}
    jobs.append({"id": i, "scene": scene, "target": np.asarray(pf.render(scene.replace(material=truth)))})
out = {"inline": pf.fit_many(jobs)}
for executor in sys.argv[1:]:
    out[executor] = pf.fit_many(jobs, executor=executor, workers=2)
json.dump(out, sys.stdout)
'''


@pytest.mark.parametrize("executor", ["dask", "local"])
def test_every_executor_at_the_top_level_of_a_plain_script(tmp_path, executor):
    """`fit_many(jobs, executor=...)` at module level of an unguarded script: Dask's
    local workers are programs of their own (they never import the script), the
    local executor runs in this process with one warning; both give the inline
    results."""
    if executor == "dask":
        _require_distributed()
    script = tmp_path / "script.py"
    script.write_text(UNGUARDED_EXECUTORS)
    proc = subprocess.run([sys.executable, str(script), executor], capture_output=True, text=True,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"}, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert [line["id"] for line in out[executor]] == [0, 1]
    for got, want in zip(out[executor], out["inline"]):
        assert "error" not in got, got
        for k, v in want["material"].items():
            np.testing.assert_allclose(got["material"][k], v, rtol=1e-6)
    warned = [ln for ln in proc.stderr.splitlines() if "WorkersWarning" in ln]
    if executor == "local":
        assert len(warned) == 1 and "running the jobs in this process" in warned[0]
    else:
        err = without_shutdown_noise(proc.stderr)  # (a worker's heartbeat cut off by the shutdown: dask's own noise)
        assert warned == [] and "Nanny" not in err and "Traceback" not in err, proc.stderr[-3000:]


def test_unguarded_caller_reads_the_main_guard(tmp_path):
    """The check behind the local executor's fallback, on scripts of each kind."""
    probe = "from phongfit._workers import unguarded_caller\n"
    cases = {
        "top.py": (probe + "print(unguarded_caller())\n", "True"),
        "guarded.py": (probe + "def main():\n    print(unguarded_caller())\n\nif __name__ == '__main__':\n    main()\n",
                       "False"),
        "inline_guard.py": (probe + "if '__main__' == __name__:\n    print(unguarded_caller())\n", "False"),
        "in_function.py": (probe + "def main():\n    print(unguarded_caller())\n\nmain()\n", "True"),
    }
    for name, (text, want) in cases.items():
        (tmp_path / name).write_text(text)
        proc = subprocess.run([sys.executable, str(tmp_path / name)], capture_output=True, text=True, cwd=tmp_path,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert proc.stdout.strip() == want, name
    proc = subprocess.run([sys.executable, "-c", probe + "print(unguarded_caller())"], capture_output=True,
                          text=True, timeout=120)
    assert proc.stdout.strip() == "False"  # no file to re-run


CLIENT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
from test_batch import memory_jobs
import distributed
import phongfit as pf


def main():
    jobs, _ = memory_jobs(2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c, \
            distributed.Client(c) as client:
        lines = pf.fit_many(jobs, executor="dask", scheduler=client)
        running = client.status == "running"
    ref = [pf.fit(j["scene"], j["target"]) for j in jobs]
    out = [{"id": l["id"], "want": j["id"], "error": l.get("error"), "material": l.get("material"),
            "ref": r.material, "running": running} for l, j, r in zip(lines, jobs, ref)]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
"""


def test_fit_many_on_a_client_the_caller_made(tmp_path):
    """A `distributed.Client` passed as `scheduler` takes the jobs and stays open.
    In a process of its own, so that no in-process Dask worker is left in the
    test process (`distributed.worker` may `os._exit(1)` when closing a broken
    one with no scheduler in the process)."""
    _require_distributed()
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    proc = subprocess.run([sys.executable, str(script), os.path.dirname(__file__)], capture_output=True, text=True,
                          timeout=600, env=_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out) == 2
    for line in out:
        assert line["id"] == line["want"] and line["error"] is None and line["running"]
        for k, want in line["ref"].items():
            np.testing.assert_allclose(line["material"][k], want, rtol=1e-6, atol=1e-12, err_msg=k)


def test_textured_jobs_are_fitted_one_at_a_time_beside_the_stacks(tmp_path, capsys):
    """A job whose scene file has a rho_d texture (and one with rho_d and shininess
    textures) is fitted as `pf.fit` fits it, its line holding the fitted texture
    inline (image order) and "batch" mode "host"; the untextured jobs still stack;
    a bad textured job is one error line; a rerun skips them all."""
    from phongfit._texture import Texture

    path, jobs, truths = write_jobs(tmp_path, 2)
    rng = np.random.default_rng(5)
    truth = 0.3 + 0.5 * rng.uniform(size=(8, 8, 3))
    gloss = np.full((4, 4, 1), 25.0)
    d = pf.default_scene(mesh={"builtin": "uv_sphere", "rings": 12, "segments": 24}, camera={"width": 32, "height": 32},
                         material=START).to_dict()
    extra = []
    for name, mat in (("tex", {"rho_d": Texture(truth)}), ("shine", {"rho_d": Texture(truth), "shininess": Texture(gloss)})):
        scene = pf.Scene.from_dict(d).replace(material=mat)
        np.save(tmp_path / f"{name}.npy", np.asarray(pf.render(scene)))
        start = {"rho_d": Texture(np.full(truth.shape, 0.4))}
        if name == "shine":
            start["shininess"] = Texture(np.full(gloss.shape, 10.0))
        pf.io.save_textured(scene.replace(material=start), tmp_path / name)
        extra.append({"id": name, "scene": f"{name}/scene.json", "target": f"{name}.npy", "free": ["rho_d", "rho_s", "shininess"]})
    extra.append({"id": "tex-lm", "scene": "tex/scene.json", "target": "tex.npy", "solver": "lm"})
    with open(path, "a") as f:
        f.write("".join(json.dumps(e) + "\n" for e in extra))
    out = tmp_path / "results.jsonl"
    assert _cli.main(["fit-many", str(path), "--out", str(out), "--workers", "0"]) == 0
    by_id = {line["id"]: line for line in map(json.loads, out.read_text().splitlines())}
    assert len(by_id) == 5
    assert by_id["tex-lm"]["error"].startswith("solver: a textured fit uses variable projection")
    for job in jobs:
        assert by_id[job["id"]]["batch"]["mode"] in ("map", "vmap") and by_id[job["id"]]["batch"]["size"] == 2
    for name in ("tex", "shine"):
        line = by_id[name]
        assert line["batch"] == {"size": 1, "devices": 1, "mode": "host"} and line["converged"], line.get("reason")
        ref = pf.fit(pf.load_scene(tmp_path / name / "scene.json"), np.load(tmp_path / f"{name}.npy"),
                     free=("rho_d", "rho_s", "shininess"))
        fitted = np.asarray(line["material"]["rho_d"], np.float64)
        assert fitted.shape == truth.shape
        np.testing.assert_allclose(fitted, np.asarray(ref.material["rho_d"]), rtol=1e-6, atol=1e-9)
        und = np.asarray(line["textures"]["rho_d"]["undetermined_map"], bool)
        assert 0 < und.sum() < und.size and (~und).sum() > 10
        assert np.max(np.abs(fitted - truth)[~und]) < 1e-3
    before = out.read_text()
    assert _cli.main(["fit-many", str(path), "--out", str(out), "--workers", "0"]) == 0
    assert out.read_text() == before  # every id done: nothing fitted or written again


def test_a_normal_map_job_is_fitted_alone_as_pf_fit_fits_it(tmp_path):
    """A job that frees its mesh's normal map (beside a rho_d texture) is fitted as
    `pf.fit` fits it, its line holding the fitted map (image order); a job that
    frees the map without a rho_d texture gets `pf.fit`'s own error line; a job's
    `texture_smoothness` is `pf.fit`'s (refused for an untextured job)."""
    import shutil

    from phongfit._texture import Texture

    sc = pf.default_scene(mesh={"builtin": "uv_sphere", "rings": 12, "segments": 24}, camera={"width": 32, "height": 32},
                          material={"rho_a": 0.0, "rho_d": 0.6, "rho_s": 0.0, "shininess": 10.0})
    rng = np.random.default_rng(1)
    tilt = np.zeros((4, 4, 3))
    tilt[..., 0] = 0.3 * rng.uniform(-1, 1, (4, 4))
    tilt[..., 2] = 1
    tilt /= np.linalg.norm(tilt, axis=-1, keepdims=True)
    m = sc.mesh
    mesh = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=Texture(tilt))
    truth = sc.replace(mesh=mesh, material={"rho_d": Texture(np.full((4, 4, 3), 0.6))})
    np.save(tmp_path / "t.npy", np.asarray(pf.render(truth)))
    flat = Texture(np.tile([0.0, 0.0, 1.0], (4, 4, 1)))
    pf.io.save_textured(truth.replace(mesh=mesh.with_normal_map(flat), material={"rho_d": Texture(np.full((4, 4, 3), 0.3))}),
                        tmp_path / "nm")
    shutil.copytree(tmp_path / "nm", tmp_path / "plain")
    d = json.loads((tmp_path / "plain" / "scene.json").read_text())
    d["material"] = {"rho_a": 0.0, "rho_d": 0.3, "rho_s": 0.0, "shininess": 10.0}
    (tmp_path / "plain" / "scene.json").write_text(json.dumps(d))
    jobs = [{"id": "nm", "scene": "nm/scene.json", "target": "t.npy", "free": ["rho_d", "normal_map"]},
            {"id": "plain", "scene": "plain/scene.json", "target": "t.npy", "free": "rho_d,normal_map"},
            {"id": "nm-prior", "scene": "nm/scene.json", "target": "t.npy", "free": ["rho_d", "normal_map"],
             "texture_smoothness": 1e-3},
            {"id": "plain-prior", "scene": "plain/scene.json", "target": "t.npy", "free": "rho_d", "texture_smoothness": 1e-3}]
    path, out = tmp_path / "jobs.jsonl", tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps(j) + "\n" for j in jobs))
    assert _cli.main(["fit-many", str(path), "--out", str(out), "--workers", "0"]) == 0
    by_id = {line["id"]: line for line in map(json.loads, out.read_text().splitlines())}
    line = by_id["nm"]
    assert line["batch"]["mode"] == "host" and line["converged"], line.get("reason")
    ref = pf.fit(pf.load_scene(tmp_path / "nm" / "scene.json"), np.load(tmp_path / "t.npy"), free=["rho_d", "normal_map"])
    fitted = np.asarray(line["normal_map"], np.float64)
    assert fitted.shape == (4, 4, 3)
    determined = np.isfinite(np.asarray(ref.standard_errors["normal_map"])[..., 0])
    assert 4 <= determined.sum() < determined.size  # (the views see some texels only)
    np.testing.assert_allclose(fitted[determined], np.asarray(ref.normal_map)[determined], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fitted[determined], tilt[determined], rtol=0, atol=1e-3)
    with pytest.raises(pf.PhongfitError) as err:
        pf.fit(pf.load_scene(tmp_path / "plain" / "scene.json"), np.load(tmp_path / "t.npy"), free=["rho_d", "normal_map"])
    assert by_id["plain"]["error"] == str(err.value)
    # texture_smoothness: pf.fit's prior on the map (its undetermined texels filled), or pf.fit's refusal
    info = by_id["nm-prior"]["textures"]["normal_map"]
    assert info["smoothness"] == 1e-3 and info["filled"] == info["undetermined"] > 0
    assert by_id["plain-prior"]["error"].startswith("texture_smoothness: applies to a textured fit only")
