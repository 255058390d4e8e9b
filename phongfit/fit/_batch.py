r"""Many fits at once: shared rasterization, and one vmapped program per static shape.

`fit_many` (in `phongfit.batch`) runs each job through `_fit`'s stages: `setup`,
`compile_program`, the solve and `report`, so that a job fitted in a batch goes
through the same lines as `fit`, but for two things done here:

- `shared_factors`: scenes that differ only in their lights (one mesh, camera,
  model matrix and shading options) are rasterized once, and the factors of all
  their lights are evaluated at the shared shading points in one program.
- `solve_batch`: fits whose `Prepared.key` is equal (free set, solver,
  tolerances, step limit, and the shapes of their data) are stacked along a
  leading axis and solved by `jax.vmap` of the one-fit program. On a machine with
  several devices the stack is sharded across them (`jax.sharding.NamedSharding`
  over a one-axis mesh), so each device solves its share. Stacks are padded (with
  copies of their last fit, whose results are dropped) to a power of two that the
  device count divides, so that few sizes are ever compiled.

A vmapped `while_loop` runs until every fit of the stack has stopped, leaving
those that stopped earlier unchanged: each fit's result is the one it has alone,
up to the order of floating-point sums.
"""

import hashlib
import threading
import time

import jax
import numpy as np

from .._prepare import RenderSpec, pack, prepare
from ._fit import Prepared, compile_program, report
from ._model import dispatch_point_factors
from ._params import FitError
from ._report import summary


def _mesh_digest(mesh) -> bytes:
    """A digest of the mesh's arrays, kept on the (immutable) mesh object."""
    cached = mesh.__dict__.get("_digest")
    if cached is not None:
        return cached
    h = hashlib.blake2b(digest_size=16)
    nmap = getattr(mesh, "normal_map", None)
    arrays = [mesh.positions, mesh.normals, mesh.faces]
    # a textured source's shading points depend on the uv and the normal map too
    arrays += [a for a in (getattr(mesh, "uv", None), None if nmap is None else nmap.texels) if a is not None]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    h.update(b"" if nmap is None else nmap.wrap.encode())
    digest = h.digest()
    if all(isinstance(a, np.ndarray) and not a.flags.writeable for a in arrays):
        object.__setattr__(mesh, "_digest", digest)
    return digest


def geometry_key(scene, dtype):
    """Scenes with equal keys have the same shading points (their lights may differ):
    the same mesh (by content), model matrix, camera and shading options. None for a
    scene whose geometry is not a mesh of numpy arrays (it is prepared alone)."""
    mesh = getattr(scene, "mesh", None)
    if mesh is None or not all(isinstance(getattr(mesh, k, None), np.ndarray) for k in ("positions", "normals", "faces")):
        return None
    flat, layout = pack((scene.model, scene.camera), np.float64)
    return (_mesh_digest(mesh), flat.tobytes(), layout, RenderSpec.of(scene), np.dtype(dtype).name)


def shared_factors(scenes, dtype, max_lights: int = 256) -> list:
    """`point_factors` of each scene, those with one `geometry_key` rasterized together:
    their lights evaluated in one call per light type (at most `max_lights` at a
    time, padded to a power of two so that few programs are compiled).

    **Returns:** per scene, its factors (the lights in its own order)."""
    return dispatch_shared_factors(scenes, dtype, max_lights)()


def dispatch_shared_factors(scenes, dtype, max_lights: int = 256):
    """`shared_factors`, dispatched (JAX runs its programs asynchronously): returns
    the function that waits for them and returns the list, so that the host can do
    other work meanwhile (`fit_many` reports the chunk before)."""
    groups: dict = {}
    for i, sc in enumerate(scenes):
        key = geometry_key(sc, dtype)
        groups.setdefault(("alone", i) if key is None or not len(sc.lights) else key, []).append(i)
    pending = []  # (members, [(chunk, fetch), ...]) or (members, fetch) for a scene alone
    for members in groups.values():
        first = scenes[members[0]]
        if len(members) == 1:
            pending.append((members, dispatch_point_factors(first, dtype)))
            continue
        by_type: dict = {}
        for i in members:
            for k, light in enumerate(scenes[i].lights):
                by_type.setdefault(light.group_key, []).append((i, k))
        frame = prepare(first, dtype=dtype)  # rasterized once for all the lights
        calls = []
        for entries in by_type.values():
            for start in range(0, len(entries), max_lights):
                chunk = entries[start : start + max_lights]
                lights = [scenes[i].lights[k] for i, k in chunk]
                lights += [lights[-1]] * (padded_size(len(lights)) - len(lights))
                calls.append((chunk, dispatch_point_factors(first, dtype, lights, frame)))
        pending.append((members, calls))

    def fetch() -> list:
        out = [None] * len(scenes)
        for members, calls in pending:
            if callable(calls):
                out[members[0]] = calls()
                continue
            rows, shared = {}, None
            for chunk, got in calls:
                cosd, sw, logx, *shared = got()
                for j, ik in enumerate(chunk):
                    rows[ik] = (cosd[j], sw[j], logx[j])
            for i in members:
                cosd, sw, logx = (np.stack([rows[(i, k)][c] for k in range(len(scenes[i].lights))]) for c in range(3))
                out[i] = (cosd, sw, logx, *shared)
        return out

    return fetch


def padded_size(n: int, devices: int = 1) -> int:
    """The stack size that `n` fits are padded to: a power of two, a multiple of `devices`."""
    size = 1 << max(n - 1, 0).bit_length()
    return -(-size // devices) * devices


#: How a stack is solved on each device: `"vmap"` (the fits vectorised, one loop
#: for all) or `"map"` (`jax.lax.map`: one after another inside one program).
MODES = ("vmap", "map")


def default_mode(devices) -> str:
    """`"vmap"` on accelerators; `"map"` on CPUs, where XLA runs this vmapped solve
    slower than the fits one after another (docs/scale.md measures both)."""
    return "map" if all(d.platform == "cpu" for d in devices) else "vmap"


def _over_stack(fn, mode: str, devices):
    """`fn` of one fit -> a function of stacks (leading axis), sharded over `devices`."""
    if mode == "vmap":
        local = jax.vmap(fn)
    else:
        local = lambda *xs: jax.lax.map(lambda t: fn(*t), xs)  # noqa: E731
    if len(devices) == 1:
        return local
    mesh = jax.sharding.Mesh(np.asarray(devices), ("fits",))
    spec = jax.sharding.PartitionSpec("fits")
    return jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


class Launched:
    """A stack of fits whose solve has been dispatched (JAX runs it asynchronously):
    `results()` waits for it and reports each fit. A thread notes when the device is
    done, so that the solve's time is the device's, not the host's wait."""

    def __init__(self, preps, out, stats, n, compile_seconds, devices, mode):
        self.preps, self.n, self.compile_seconds = preps, n, compile_seconds
        self.devices, self.mode, self.size = len(devices), mode, len(jax.tree_util.tree_leaves(out)[0])
        self._out, self._stats = out, stats
        self._t0 = time.perf_counter()
        self._done = None
        self._thread = threading.Thread(target=self._wait, daemon=True)
        self._thread.start()

    def _wait(self):
        jax.block_until_ready((self._out, self._stats))
        self._done = time.perf_counter()

    def results(self) -> list:
        """One `FitResult` per fit, in order."""
        self._thread.join()
        out, st = jax.device_get((self._out, self._stats))
        fit_seconds = (self._done - self._t0) / self.n
        compile_seconds = self.compile_seconds / self.n
        summaries = summary(st, self.preps[0].dtype)  # the stack's, in one batched call
        return [
            report(p, jax.tree.map(lambda x, j=j: x[j], out), jax.tree.map(lambda x, j=j: x[j], st),
                   fit_seconds, compile_seconds, summarized=tuple(x[j] for x in summaries))
            for j, p in enumerate(self.preps)
        ]


def launch_batch(preps: list[Prepared], devices=None, mode: str | None = None) -> Launched:
    """Stack fits of one `Prepared.key`, split them across `devices` (default: all of
    JAX's), and dispatch their solve (vmapped or mapped on each device: `mode`,
    default `default_mode`) without waiting for it.

    Each result's `fit_seconds` and `compile_seconds` are the stack's divided equally
    among its fits (the solve's time runs from its dispatch to the device's end).
    """
    if not preps:
        raise ValueError("launch_batch: no fits")
    key = preps[0].key
    if any(p.key != key for p in preps):
        raise ValueError("launch_batch: the fits do not share one static shape (Prepared.key)")
    devices = list(jax.devices() if devices is None else devices)
    mode = default_mode(devices) if mode is None else mode
    if mode not in MODES:
        raise FitError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    n = len(preps)
    size = padded_size(n, len(devices))
    items = preps + [preps[-1]] * (size - n)
    args = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *[p.args for p in items])
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.asarray(devices), ("fits",))
        args = jax.device_put(args, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("fits")))
    else:
        args = jax.device_put(args, devices[0])
    tag = (mode, size, tuple(d.id for d in devices))
    wrap = lambda fn: _over_stack(fn, mode, devices)  # noqa: E731
    (run, stats), compile_seconds = compile_program(preps[0], args=args, wrap=wrap, tag=tag)
    data, base, _ = args
    out = run(*args)
    return Launched(preps, out, stats(out[0], base, data), n, compile_seconds, devices, mode)


def solve_batch(preps: list[Prepared], devices=None, mode: str | None = None) -> list:
    """`launch_batch(...).results()`: one `FitResult` per fit, in order."""
    return launch_batch(preps, devices, mode).results() if preps else []
