"""The visibility pass in float32: a prototype, measured and not built (issue 23).

In-process paired rounds of variants of `_raster.visibility64` (a copy of its body
at 11f9280, with switches), each jitted under x64 on the benchmark's icosphere at
512x512 (`bench_render.scene_file`), 5 moved eyes a round; prints each variant's
median ms and its per-round ratio to the first (median [min-max]), and how many
pixels differ from the first (the float32 variants are unguarded: no fallback).

- base: the float64 pass; div: the tile row by `lax.div` (landed);
- f32edges: the edge functions in float32, the depth in float64 (two table gathers);
- all32: edges, depth and an int32 key in float32 (what a guarded pass could at
  best approach: it would add the bound test and the fallback);
- flat8*: the tile's 8 candidates on one axis (8 float32 lanes = one AVX2 vector),
  float64 / float32 edges / all 32-bit;
- noscatter: the scatter-min replaced by a contiguous update (the scatter's share).

    python experiments/ab_raster_f32.py --sizes 3 6 --rounds 5
"""

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_render import moved_scenes, scene_file

import phongfit as pf
from phongfit import _raster as R

jax.config.update("jax_enable_x64", True)


def vis_variant(pos_clip, faces, width, height, variant):
    f, zplane, i0, j0, bw, count = R._setup(pos_clip, faces, width, height)
    num_faces = faces.shape[0]
    dtype = f.dtype
    tx, ty = R._TILE
    chunk = R._TILE_CHUNK
    bh = jnp.where(bw > 0, count // jnp.maximum(bw, 1), 0)
    ntx = (bw + tx - 1) // tx
    ntiles = (ntx * ((bh + ty - 1) // ty)).astype(jnp.int64)
    starts = jnp.cumsum(ntiles) - ntiles
    num_tiles = jnp.sum(ntiles)
    has = ntiles > 0
    size = num_faces + chunk + 1
    slot = jnp.where(has, jnp.cumsum(has.astype(jnp.int32)) - 1, size)
    sentinel = jnp.iinfo(jnp.int64).max
    c_tri = jnp.zeros(size, jnp.int32).at[slot].set(jnp.arange(num_faces, dtype=jnp.int32), mode="drop")
    c_start = jnp.full(size, sentinel, jnp.int64).at[slot].set(starts, mode="drop")
    num_chunks = (num_tiles + chunk - 1) // chunk
    ftab = jnp.concatenate([f.reshape(num_faces, 9), zplane], 1)
    ftab32 = ftab.astype(jnp.float32)
    tie = (f[..., 0] > 0) | ((f[..., 0] == 0) & (f[..., 1] > 0))
    itab = jnp.stack([i0, j0, i0 + bw - 1, j0 + bh - 1, ntx, tie[:, 0], tie[:, 1], tie[:, 2]], 1, dtype=jnp.int32)
    npix = width * height
    u = jnp.arange(tx, dtype=jnp.int32)
    v = jnp.arange(ty, dtype=jnp.int32)
    lane = jnp.arange(chunk, dtype=jnp.int64)
    id_bits = max(1, int(num_faces).bit_length())
    depth_bits = 62 - id_bits
    empty = jnp.iinfo(jnp.int64).max
    k32 = variant in ("all32", "flat8_32")
    def tiles_of(c):
        first = c.astype(jnp.int64) * chunk
        base = jnp.searchsorted(c_start, first, side="right").astype(jnp.int64) - 1
        run = jax.lax.dynamic_slice(c_start, (base + 1,), (chunk,)) - first
        marks = jnp.zeros(chunk, jnp.int32).at[jnp.where(run < chunk, run, chunk)].add(1, mode="drop")
        k = base + jnp.cumsum(marks).astype(jnp.int64)
        return c_tri[jnp.clip(k, 0, num_faces - 1)], first + lane
    def key_pass(c, zkey):
        t, g = tiles_of(c)
        it = itab[t]
        ft = (ftab32 if variant in ("f32edges", "all32", "flat8_e32", "flat8_32") else ftab)[t]
        ftd = ftab[t]
        local = (g - starts[t]).astype(jnp.int32)
        if variant == "div":
            row = jax.lax.div(local, jnp.maximum(it[:, 4], 1))
        elif variant == "fdiv":
            row = jnp.floor((local.astype(jnp.float64) + 0.5) / jnp.maximum(it[:, 4], 1).astype(jnp.float64)).astype(jnp.int32)
        else:
            row = local // jnp.maximum(it[:, 4], 1)
        col = local - row * it[:, 4]
        if variant.startswith("flat8"):
            u8 = jnp.tile(u, ty)
            v8 = jnp.repeat(v, tx)
            px = (it[:, 0] + col * tx)[:, None, None] + u8[None, None, :]
            py = (it[:, 1] + row * ty)[:, None, None] + v8[None, None, :]
        else:
            px = (it[:, 0] + col * tx)[:, None, None] + u[None, None, :]
            py = (it[:, 1] + row * ty)[:, None, None] + v[None, :, None]
        ok = (px <= it[:, 2, None, None]) & (py <= it[:, 3, None, None]) & (g < num_tiles)[:, None, None]
        edt = jnp.float32 if variant in ("f32edges", "all32", "flat8_e32", "flat8_32") else dtype
        cx = px.astype(edt) * 256.0 + 128.0
        cy = py.astype(edt) * 256.0 + 128.0
        inside = ok
        for k in range(3):
            a, b, d = (ft[:, 3 * k + m, None, None] for m in range(3))
            e = a * cx + b * cy + d
            inside = inside & ((e > 0) | ((e == 0) & (it[:, 5 + k, None, None] != 0)))
        if k32:
            z_ndc = ft[:, 9, None, None] * cx + ft[:, 10, None, None] * cy + ft[:, 11, None, None]
        else:
            cxd = px.astype(dtype) * 256.0 + 128.0
            cyd = py.astype(dtype) * 256.0 + 128.0
            z_ndc = ftd[:, 9, None, None] * cxd + ftd[:, 10, None, None] * cyd + ftd[:, 11, None, None]
        inside = inside & (z_ndc >= -1) & (z_ndc <= 1)
        depth = 0.5 * z_ndc + 0.5
        pix = jnp.clip(py * width + px, 0, npix - 1).reshape(-1)
        if k32:
            q = jnp.floor(depth * float(2 ** (31 - id_bits))).astype(jnp.int32).reshape(-1)
            key = (q << id_bits) | jnp.broadcast_to(t[:, None], (chunk, tx * ty)).reshape(-1)
            key = jnp.where(inside.reshape(-1), key, jnp.iinfo(jnp.int32).max)
        else:
            q = jnp.floor(depth * float(2**depth_bits)).astype(jnp.int64).reshape(-1)
            key = (q << id_bits) | jnp.broadcast_to(t[:, None], (chunk, tx * ty)).reshape(-1).astype(jnp.int64)
            key = jnp.where(inside.reshape(-1), key, empty)
        if variant == "noscatter":
            start = (c.astype(jnp.int64) * 7919) % (npix - chunk * 8)
            cur = jax.lax.dynamic_slice(zkey, (start,), (chunk * 8,))
            return jax.lax.dynamic_update_slice(zkey, jnp.minimum(cur, key), (start,))
        return zkey.at[pix].min(key, mode="drop")
    init = jnp.full(npix, jnp.iinfo(jnp.int32).max if k32 else empty, jnp.int32 if k32 else jnp.int64)
    zkey = jax.lax.fori_loop(0, num_chunks.astype(jnp.int32), key_pass, init)
    emp = jnp.iinfo(zkey.dtype).max
    ids = jnp.where(zkey < emp, zkey & ((1 << id_bits) - 1), -1).astype(jnp.int32)
    return ids.reshape(height, width)

def clip_of(subdiv, n=5):
    scene = pf.load_scene(scene_file(subdiv, 512))
    out = []
    for s in moved_scenes(scene, n):
        out.append((jnp.asarray(np.asarray(pf.transform(s).pos_clip), jnp.float64), jnp.asarray(s.mesh.faces, jnp.int32)))
    return out

def _main():
  pass

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 6])
    ap.add_argument("--variants", nargs="+", default=["base", "f32edges", "all32", "flat8", "flat8_e32", "flat8_32", "div"])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    variants, rounds = args.variants, args.rounds
    for subdiv in args.sizes:
        data = clip_of(subdiv)
        fns = {v: jax.jit(functools.partial(vis_variant, width=512, height=512, variant=v)) for v in variants}
        ref = None
        for v in variants:
            r = np.asarray(fns[v](*data[0]))
            if ref is None:
                ref = r
            print(v, "diff px vs first:", int((r != ref).sum()))
        res = {v: [] for v in variants}
        for _ in range(rounds):
            for v in variants:
                ts = []
                for p, fc in data:
                    t0 = time.perf_counter()
                    fns[v](p, fc).block_until_ready()
                    ts.append(time.perf_counter() - t0)
                res[v].append(np.median(ts))
        b = np.array(res[variants[0]])
        for v in variants:
            x = np.array(res[v])
            print(subdiv, v, "ms %.1f" % (1e3 * np.median(x)), f"ratio {np.median(x / b):.2f} [{(x / b).min():.2f}-{(x / b).max():.2f}]")


if __name__ == "__main__":
    main()
