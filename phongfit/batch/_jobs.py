"""Job files (JSON lines) and what one job loads: scene, target, mask, fit options.

A job is one JSON object per line, as `phongfit fit` takes its inputs:

    {"id": "chair-12", "scene": "chair.json", "target": "chair-12.exr",
     "free": ["rho_d", "shininess"], "solver": "varpro", "mask": "m.png", "max_steps": 100}

Relative paths are read from the job file's folder. In Python a job may also hold
a `Scene` and an image array in place of the paths.
"""

import json
import os

from .._errors import PhongfitError
from .._files import InputFileError, read_input

#: The keys a job may have, besides "id".
JOB_KEYS = ("scene", "target", "mask", "free", "solver", "max_steps", "rtol", "atol", "saturation",
            "texture_smoothness", "photometric_stereo", "images")
IMAGE_IN = (".exr", ".png", ".jpg", ".jpeg", ".npy")


class JobFileError(PhongfitError, ValueError):
    """A job file that cannot be run at all (not JSON lines, ids missing or repeated)."""


class JobError(PhongfitError, ValueError):
    """One job cannot run (its result is an error line; the other jobs go on)."""


def check_id(job_id, where: str):
    if isinstance(job_id, bool) or not isinstance(job_id, (str, int)):
        raise JobFileError(f"{where}: \"id\" must be a string or an integer, got {json.dumps(job_id)}")
    return job_id


def read_jobs(path) -> list[dict]:
    """The jobs of a JSON-lines file, each with `"_dir"` (the file's folder) added.

    Blank lines are skipped. A line that is not a JSON object, or whose `"id"` is
    missing, not a string or integer, or repeated, refuses the whole file
    (`JobFileError`, one line naming the line number)."""
    path = os.fspath(path)
    try:
        text = read_input(path, "text", max_bytes=1 << 30).decode("utf-8")
    except InputFileError as err:
        raise JobFileError(f"jobs: {err}") from None
    except UnicodeDecodeError:
        raise JobFileError(f"jobs: {path}: not UTF-8 text") from None
    folder = os.path.dirname(os.path.abspath(path))
    jobs, seen = [], {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}: line {n}"
        try:
            job = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as err:
            raise JobFileError(f"{where}: not valid JSON ({getattr(err, 'msg', err)})") from None
        if not isinstance(job, dict):
            raise JobFileError(f"{where}: a job must be a JSON object")
        seen[_new_id(job, where, seen, "line")] = n
        job["_dir"] = folder
        jobs.append(job)
    return jobs


def _new_id(job: dict, where: str, seen: dict, place: str | None):
    """The job's checked id, refused when missing or already in `seen` (id -> where
    it was: a line number when `place` is "line")."""
    if "id" not in job:
        raise JobFileError(f"{where}: the job has no \"id\"")
    job_id = check_id(job["id"], where)
    if job_id in seen:
        first = f" ({place} {seen[job_id]})" if place else ""
        raise JobFileError(f"{where}: id {json.dumps(job_id)} is repeated{first}")
    return job_id


def check_jobs(jobs) -> list[dict]:
    """In-memory jobs (dicts with an `"id"`), checked as `read_jobs` checks a file."""
    out, seen = [], {}
    for n, job in enumerate(jobs):
        where = f"jobs[{n}]"
        if not isinstance(job, dict):
            raise JobFileError(f"{where}: a job must be a dict, got {type(job).__name__}")
        seen[_new_id(job, where, seen, None)] = n
        out.append(job)
    return out


def _path(job, key):
    value = job[key]
    if not isinstance(value, (str, os.PathLike)):
        return value
    value = os.fspath(value)
    return value if os.path.isabs(value) else os.path.join(job.get("_dir", "."), value)


def _image_path(job, key) -> str:
    path = _path(job, key)
    ext = os.path.splitext(path)[1].lower()
    if ext not in IMAGE_IN:
        raise JobError(f"{key}: {path}: unsupported extension {ext or '(none)'!r} (use one of: {', '.join(IMAGE_IN)})")
    return path


def load_job(job: dict, scenes: dict | None = None):
    """A job's `(scene, target, fit keyword arguments)`, loaded as `phongfit fit` loads
    its inputs: an 8-bit (PNG, JPEG) target is saturated at 1, a mask image's pixels
    with mean RGB above 0.5 are fitted. `scenes` caches loaded scene files by path
    (so that jobs of one scene share its mesh).

    Raises `JobError` (or the loaders' own errors) with one line for a bad job."""
    import numpy as np

    from .._scene_io import Scene, load_scene
    from ..io import load_image

    unknown = sorted(set(job) - set(JOB_KEYS) - {"id", "_dir"})
    if unknown:
        raise JobError(f"unknown key {unknown[0]!r} (a job has: id, {', '.join(JOB_KEYS)})")
    if "photometric_stereo" in job or "images" in job:
        raise JobError(
            "photometric_stereo: photometric-stereo jobs are not supported yet "
            "(pf.load_photometric_stereo is not in this version of phongfit)"
        )
    for key in ("scene", "target"):
        if key not in job:
            raise JobError(f"the job has no {key!r}")
    kwargs = {k: job[k] for k in ("free", "solver", "max_steps", "rtol", "atol", "saturation", "texture_smoothness")
              if k in job}

    scene = job["scene"]
    if not isinstance(scene, Scene):
        path = _path(job, "scene")
        if not isinstance(path, str):
            raise JobError(f"scene: expected a path to a scene file, got {type(scene).__name__}")
        if scenes is not None and path in scenes:
            scene = scenes[path]
        else:
            scene = load_scene(path)
            if scenes is not None:
                scenes[path] = scene
    target = job["target"]
    h, w = scene.camera.height, scene.camera.width
    if isinstance(target, (str, os.PathLike)):
        path = _image_path(job, "target")
        target = load_image(path)
        if target.shape[:2] != (h, w):
            raise JobError(f"target: {path} is {target.shape[1]}x{target.shape[0]} pixels but the scene renders {w}x{h}")
        if os.path.splitext(path)[1].lower() in (".png", ".jpg", ".jpeg"):
            kwargs.setdefault("saturation", 1.0)  # an 8-bit target clips at 1
    mask = job.get("mask")
    if isinstance(mask, (str, os.PathLike)):
        path = _image_path(job, "mask")
        image = load_image(path)
        if image.shape[:2] != (h, w):
            raise JobError(f"mask: {path} is {image.shape[1]}x{image.shape[0]} pixels but the scene renders {w}x{h}")
        mask = np.mean(image[:, :, :3], axis=2) > 0.5
    if mask is not None:
        kwargs["mask"] = mask
    return scene, target, kwargs
