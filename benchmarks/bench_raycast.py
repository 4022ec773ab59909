"""Ray-casting throughput on the thesis scene: jaxscan against NumPy and Open3D (Embree).

Usage::

    .venv/bin/python benchmarks/bench_raycast.py            # full run, writes results
    .venv/bin/python benchmarks/bench_raycast.py --quick    # 1e3 and 1e5 rays, prints only

Scene: `jaxscan.mesh.thesis_scene()` (0.1 m cube at (0.5, 0, 0) inside a 4 x 4 x 3 m room),
24 triangles. Rays: from the sensor origin over a Hokuyo-like fan (1024 steps a revolution,
240 deg field of view, so 683 beams a revolution) panned +-12 deg about y, one revolution
after another, so every ray hits the cube or the room.

Measured, in one process and one run: `raycast` on the 24 triangles (flat (N, 3) rays and
as 64 trajectories, a `vmap` over (64, N/64, 3)), `cast_scene` (target posed by a 4x4 pose;
per-trajectory poses in the batched case), float32 and float64; a float64 NumPy
Möller–Trumbore (vectorised over triangles and rays, in chunks); Open3D's
`o3d.t.geometry.RaycastingScene` when importable. Each JAX function is `jit`-ed; the first
call (compile + run) is reported apart from the steady state, which is the best of several
repeats (the machine is shared, so the minimum is the least disturbed run), each ending in
`block_until_ready`. JAX returns the full `Hits` (range, triangle, incidence, point,
normal, hit); Open3D returns t_hit, geometry and primitive ids, uvs and normals.

Ray counts that are not round (issue 22): 683 (a URG-04LX revolution), 1,081 (a UTM-30LX
revolution), 36,571 (one simulated second of the default scanner) and 99,681, each timed
round robin beside a round neighbour (688, 1,088, 36,572, 99,968 = 64 x 1562, the counts
the issue compared them with) and Open3D at the same odd count; the ratio odd / round of
rays per second is measured in the same rounds. Goal: no ratio below 0.8.

Full runs write `benchmarks/results/raycast.json` and `benchmarks/results/raycast.md`
(atomically: an interrupted run leaves the previous results).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from jaxscan import mesh, raycast  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
N_TRAJ = 64
# (odd count, round neighbour): timed together in the "counts" section.
COUNT_PAIRS = [(683, 688), (1081, 1088), (36571, 36572), (99681, 99968)]
QUICK_PAIRS = [(683, 688), (36571, 36572)]
GOAL_RATIO = 0.8


def hokuyo_rays(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) origins (all zero) and unit directions of a panned Hokuyo fan."""
    steps, fov = 1024, np.deg2rad(240.0)
    d_theta = 2 * np.pi / steps
    beams = int(np.floor(fov / d_theta)) + 1  # psi_k = -fov/2 + k d_theta <= fov/2
    k = np.arange(n)
    psi = -fov / 2 + (k % beams) * d_theta
    rev = k // beams
    period = 36  # revolutions a pan sweep (1 s at 28 ms a revolution)
    phase = (rev % (2 * period)) / period
    pan = np.deg2rad(12.0) * np.where(phase < 1, 2 * phase - 1, 3 - 2 * phase)
    dx, dy = np.cos(psi), -np.sin(psi)
    d = np.stack([np.cos(pan) * dx, dy, -np.sin(pan) * dx], axis=-1)
    return np.zeros_like(d), d


def numpy_moller_trumbore(o, d, v, f, chunk=4096):
    """float64 reference: Algorithm 2 vectorised over (T, chunk) arrays, nearest hit per ray.

    Written the fast way for NumPy (per-component arithmetic on (T, chunk) arrays, no
    np.cross/einsum over size-3 axes, chunks that stay in cache); returns (range, index)
    with NaN / -1 on a miss.
    """
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    v0 = v[f[:, 0]]
    e1 = v[f[:, 1]] - v0
    e2 = v[f[:, 2]] - v0
    n_len = np.linalg.norm(np.cross(e1, e2), axis=-1)[:, None]
    v0x, v0y, v0z = (v0[:, k : k + 1] for k in range(3))
    e1x, e1y, e1z = (e1[:, k : k + 1] for k in range(3))
    e2x, e2y, e2z = (e2[:, k : k + 1] for k in range(3))
    out = np.empty(len(o))
    idx = np.empty(len(o), dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for start in range(0, len(o), chunk):
            ox, oy, oz = (o[start : start + chunk, k] for k in range(3))
            dx, dy, dz = (d[start : start + chunk, k] for k in range(3))
            ax, ay, az = ox - v0x, oy - v0y, oz - v0z
            px = dy * e2z - dz * e2y
            py = dz * e2x - dx * e2z
            pz = dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            inv = 1.0 / det
            u = (ax * px + ay * py + az * pz) * inv
            qx = ay * e1z - az * e1y
            qy = az * e1x - ax * e1z
            qz = ax * e1y - ay * e1x
            w = (dx * qx + dy * qy + dz * qz) * inv
            s = (e2x * qx + e2y * qy + e2z * qz) * inv
            ok = (np.abs(det) > 1e-12 * n_len) & (u >= 0) & (w >= 0) & (u + w <= 1) & (s > 1e-9)
            s = np.where(ok, s, np.inf)
            i = np.argmin(s, axis=0)
            r = s[i, np.arange(s.shape[1])]
            out[start : start + chunk] = np.where(np.isfinite(r), r, np.nan)
            idx[start : start + chunk] = np.where(np.isfinite(r), i, -1)
    return out, idx


def _rti(hits):
    return hits.range, hits.triangle, hits.incidence


def best_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def machine_info():
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
        "numpy": np.__version__,
        "device": str(jax.devices()[0]),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        # Other jobs share this machine: the 1-minute load average at the start of the run.
        "load_average_1min": os.getloadavg()[0],
    }
    try:
        import jaxlib

        info["jaxlib"] = jaxlib.__version__
    except Exception:  # pragma: no cover
        pass
    return info


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1e3 and 1e5 rays, no files")
    parser.add_argument("--repeats", type=int, default=None, help="steady-state repeats")
    parser.add_argument("--write", action="store_true", help="write results even if --quick")
    args = parser.parse_args(argv)
    sizes = [10**3, 10**5] if args.quick else [10**3, 10**5, 10**6]

    def repeats_for(n):
        if args.repeats:
            return args.repeats
        return {10**3: 50, 10**5: 20}.get(n, 10) if not args.quick else 5

    try:
        import open3d as o3d
    except Exception as err:  # optional extra "bench"
        o3d = None
        print(f"open3d not importable ({err}); skipping it")

    pairs = QUICK_PAIRS if args.quick else COUNT_PAIRS
    info = machine_info()
    if o3d is not None:
        info["open3d"] = o3d.__version__
    print(json.dumps(info))
    records = []

    def record(impl, dtype, layout, n, first, best, repeats, note="", section="sizes"):
        rec = {
            "section": section,
            "impl": impl,
            "dtype": dtype,
            "layout": layout,
            "n_rays": n,
            "first_call_s": first,
            "compile_s": None if first is None else max(first - best, 0.0),
            "best_s": best,
            "rays_per_s": n / best,
            "repeats": repeats,
            "note": note,
        }
        records.append(rec)
        comp = "" if first is None else f"  first call {first:7.3f} s"
        print(f"{impl:18s} {dtype:7s} {layout:10s} {n:8d}  {best * 1e3:9.3f} ms  "
              f"{n / best:10.3e} rays/s{comp}")  # fmt: skip

    scene64 = mesh.thesis_scene(dtype=jnp.float64)
    world64 = mesh.concatenate(
        [mesh.transform(scene64.target, scene64.target_pose), *scene64.background], name="world"
    )
    v64 = np.asarray(world64.vertices)
    f32i = np.asarray(world64.triangles)

    cast_flat = jax.jit(raycast.raycast)
    # What the simulator consumes (range, triangle, incidence): XLA drops the other fields.
    cast_rti = jax.jit(lambda o, d, v, f: _rti(raycast.raycast(o, d, v, f)))
    cast_traj = jax.jit(jax.vmap(raycast.raycast, in_axes=(0, 0, None, None)))
    scene_flat = jax.jit(raycast.cast_scene)
    scene_traj = jax.jit(jax.vmap(raycast.cast_scene, in_axes=(None, 0, 0, 0)))

    checks = {}
    for n_req in sizes:
        o_np, d_np = hokuyo_rays(n_req)
        n_t = n_req // N_TRAJ
        reps = repeats_for(n_req)
        # (impl, dtype, layout, n_rays, callable returning when done, first-call seconds)
        cases = []

        ref = numpy_moller_trumbore(o_np, d_np, v64, f32i)
        cases.append(
            (
                "numpy-mt", "float64", "flat", n_req,
                lambda o=o_np, d=d_np: numpy_moller_trumbore(o, d, v64, f32i), None,
            )
        )  # fmt: skip

        if o3d is not None:
            o3_scene = o3d.t.geometry.RaycastingScene()
            for m in (mesh.transform(scene64.target, scene64.target_pose), *scene64.background):
                o3_scene.add_triangles(
                    o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                    o3d.core.Tensor(np.asarray(m.triangles, np.uint32)),
                )
            rays_t = o3d.core.Tensor(np.concatenate([o_np, d_np], axis=1).astype(np.float32))
            out = o3_scene.cast_rays(rays_t)  # first call builds the BVH
            cases.append(
                (
                    "open3d-embree", "float32", "flat", n_req,
                    lambda s=o3_scene, r=rays_t: s.cast_rays(r)["t_hit"].numpy(), None,
                )
            )  # fmt: skip
            r_o3 = out["t_hit"].numpy()
            checks[f"open3d_vs_numpy_max_abs_m@{n_req}"] = float(
                np.nanmax(np.abs(np.where(np.isinf(r_o3), np.nan, r_o3) - ref[0]))
            )

        for dt in ("float32", "float64"):
            o = jnp.asarray(o_np, dt)
            d = jnp.asarray(d_np, dt)
            v = jnp.asarray(v64, dt)
            f = jnp.asarray(f32i)
            ot = o[: N_TRAJ * n_t].reshape(N_TRAJ, n_t, 3)
            dtr = d[: N_TRAJ * n_t].reshape(N_TRAJ, n_t, 3)
            sc = mesh.thesis_scene(dtype=dt)
            # One target pose a trajectory: the cube shifted a few mm along y each.
            poses = np.broadcast_to(np.asarray(sc.target_pose), (N_TRAJ, 4, 4)).copy()
            poses[:, 1, 3] = np.linspace(-0.01, 0.01, N_TRAJ)
            poses = jnp.asarray(poses, dt)[:, None]
            jax_cases = [
                ("jax-raycast", "flat", n_req, cast_flat, (o, d, v, f)),
                ("jax-raycast-rti", "flat", n_req, cast_rti, (o, d, v, f)),
                ("jax-raycast", f"{N_TRAJ}x{n_t}", N_TRAJ * n_t, cast_traj, (ot, dtr, v, f)),
                ("jax-cast_scene", "flat", n_req, scene_flat, (sc, o, d, sc.target_pose)),
                ("jax-cast_scene", f"{N_TRAJ}x{n_t}", N_TRAJ * n_t, scene_traj,
                 (sc, ot, dtr, poses)),
            ]  # fmt: skip
            for impl, layout, n, fn, fargs in jax_cases:
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*fargs))  # compile + first run
                first = time.perf_counter() - t0
                run = lambda fn=fn, a=fargs: jax.block_until_ready(fn(*a))  # noqa: E731
                cases.append((impl, dt, layout, n, run, first))
            hits = cast_flat(o, d, v, f)
            checks[f"raycast_{dt}_vs_numpy_max_abs_m@{n_req}"] = float(
                np.nanmax(np.abs(np.asarray(hits.range, np.float64) - ref[0]))
            )
            checks[f"raycast_{dt}_triangle_mismatch@{n_req}"] = float(
                np.mean(np.asarray(hits.triangle) != ref[1])
            )

        # Round robin: every implementation is timed once a round, so that load from other
        # jobs on the shared machine falls on all of them alike; the best round counts.
        times = [[] for _ in cases]
        for r in range(reps):
            for k, case in enumerate(cases):
                if case[0] == "numpy-mt" and r >= max(1, min(reps, 3 if n_req >= 10**6 else 10)):
                    continue  # NumPy at 1e6 rays takes about a second a run
                t0 = time.perf_counter()
                case[4]()
                times[k].append(time.perf_counter() - t0)
        for case, ts in zip(cases, times, strict=True):
            impl, dt, layout, n, _, first = case
            record(impl, dt, layout, n, first, min(ts), len(ts))

    # Ratios against the references measured in the same run, at the same requested size.
    def ref_rate(impl, n):
        for r in records:
            if r["section"] == "sizes" and r["impl"] == impl and abs(r["n_rays"] - n) <= N_TRAJ:
                return r["rays_per_s"]
        return None

    run_counts(pairs, args, o3d, v64, f32i, record)
    count_ratios(records)

    for r in records:
        if r["impl"].startswith("jax") and r["section"] == "sizes":
            n_req = min(sizes, key=lambda s, n=r["n_rays"]: abs(s - n))
            np_rate = ref_rate("numpy-mt", n_req)
            o3_rate = ref_rate("open3d-embree", n_req)
            r["x_numpy"] = r["rays_per_s"] / np_rate if np_rate else None
            r["x_open3d"] = r["rays_per_s"] / o3_rate if o3_rate else None

    print(json.dumps(checks, indent=1))
    md = render_markdown(records, info, checks)
    print(md)
    if not args.quick or args.write:
        from jaxscan import _files

        # Atomic (temporary file, then rename): an interrupted run leaves the last results.
        _files.write_text(
            os.path.join(RESULTS, "raycast.json"),
            json.dumps({"machine": info, "records": records, "checks": checks}, indent=1),
        )
        _files.write_text(os.path.join(RESULTS, "raycast.md"), md)
        print(f"wrote {RESULTS}/raycast.json and raycast.md")


def open3d_scene(o3d, scene64):
    """Open3D's RaycastingScene of the thesis scene (the target moved to its pose)."""
    o3_scene = o3d.t.geometry.RaycastingScene()
    for m in (mesh.transform(scene64.target, scene64.target_pose), *scene64.background):
        o3_scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(m.triangles, np.uint32)),
        )
    return o3_scene


def run_counts(pairs, args, o3d, v64, f32i, record):
    """Each (odd, round) pair of ray counts: flat `raycast`, `raycast` (range, triangle,
    incidence) and `cast_scene`, float32 and float64, and Open3D at the odd count, all timed
    round robin in the same rounds; records in section "counts"."""
    scene64 = mesh.thesis_scene(dtype=jnp.float64)
    o3_scene = None if o3d is None else open3d_scene(o3d, scene64)
    for odd, even in pairs:
        reps = args.repeats or (5 if args.quick else (50 if even < 10**4 else 20))
        cases = []
        if o3_scene is not None:
            o_np, d_np = hokuyo_rays(odd)
            rays_t = o3d.core.Tensor(np.concatenate([o_np, d_np], axis=1).astype(np.float32))
            o3_scene.cast_rays(rays_t)
            run = lambda s=o3_scene, r=rays_t: s.cast_rays(r)["t_hit"].numpy()  # noqa: E731
            cases.append(("open3d-embree", "float32", odd, run, None))
        for dt in ("float32", "float64"):
            sc = mesh.thesis_scene(dtype=dt)
            v = jnp.asarray(v64, dt)
            f = jnp.asarray(f32i)
            for n in (odd, even):
                o_np, d_np = hokuyo_rays(n)
                o, d = jnp.asarray(o_np, dt), jnp.asarray(d_np, dt)
                # Fresh jitted functions: a count is one compile, timed apart from the runs.
                fns = [
                    ("jax-raycast", jax.jit(lambda *a: raycast.raycast(*a)), (o, d, v, f)),
                    ("jax-raycast-rti", jax.jit(lambda *a: _rti(raycast.raycast(*a))),
                     (o, d, v, f)),
                    ("jax-cast_scene", jax.jit(lambda *a: raycast.cast_scene(*a)),
                     (sc, o, d, sc.target_pose)),
                ]  # fmt: skip
                for impl, fn, fargs in fns:
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(*fargs))
                    first = time.perf_counter() - t0
                    run = lambda fn=fn, a=fargs: jax.block_until_ready(fn(*a))  # noqa: E731
                    cases.append((impl, dt, n, run, first))
        times = [[] for _ in cases]
        for _ in range(reps):
            for k, case in enumerate(cases):
                t0 = time.perf_counter()
                case[3]()
                times[k].append(time.perf_counter() - t0)
        for (impl, dt, n, _, first), ts in zip(cases, times, strict=True):
            note = f"pair {odd}/{even}"
            record(impl, dt, "flat", n, first, min(ts), len(ts), note=note, section="counts")


def count_ratios(records):
    """For each odd count's record: x_round (rays/s against its round neighbour, same
    implementation and dtype, same rounds) and x_open3d (against Open3D at the odd count)."""
    counts = [r for r in records if r["section"] == "counts"]
    for r in counts:
        odd, even = (int(x) for x in r["note"].split()[1].split("/"))
        if r["n_rays"] != odd or not r["impl"].startswith("jax"):
            continue
        same = [c for c in counts if c["note"] == r["note"]]
        for c in same:
            if c["impl"] == r["impl"] and c["dtype"] == r["dtype"] and c["n_rays"] == even:
                r["x_round"] = r["rays_per_s"] / c["rays_per_s"]
            if c["impl"] == "open3d-embree":
                r["x_open3d"] = r["rays_per_s"] / c["rays_per_s"]


def render_counts(records):
    """Markdown lines of the "counts" section (empty when it did not run)."""
    odd = [r for r in records if r["section"] == "counts" and "x_round" in r]
    if not odd:
        return []
    rate = {
        (r["impl"], r["dtype"], r["n_rays"]): r["rays_per_s"]
        for r in records
        if r["section"] == "counts"
    }
    lines = [
        "",
        "## Ray counts that are not round (issue 22)",
        "",
        "Each odd count is timed round robin with its round neighbour (and Open3D at the odd "
        "count) in the same rounds; `x round` = rays/s at the odd count / rays/s at the "
        f"round one, same implementation and dtype. Goal: no `x round` below {GOAL_RATIO}.",
        "",
        "| implementation | dtype | rays | rays/s | round rays | round rays/s | x round "
        f"| >= {GOAL_RATIO}x round | x Open3D |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for r in odd:
        even = int(r["note"].split()[1].split("/")[1])
        xo = "" if r.get("x_open3d") is None else f"{r['x_open3d']:.2f}"
        ok = "yes" if r["x_round"] >= GOAL_RATIO else "no"
        lines.append(
            f"| {r['impl']} | {r['dtype']} | {r['n_rays']} | {r['rays_per_s']:.3e} | {even} | "
            f"{rate[(r['impl'], r['dtype'], even)]:.3e} | {r['x_round']:.2f} | {ok} | {xo} |"
        )
    o3 = [r for r in records if r["section"] == "counts" and r["impl"] == "open3d-embree"]
    if o3:
        lines += ["", "Open3D at the odd counts: " + ", ".join(
            f"{r['n_rays']} rays {r['rays_per_s']:.3e} rays/s" for r in o3
        ) + "."]  # fmt: skip
    return lines


def render_markdown(records, info, checks):
    lines = [
        "# Ray casting throughput: thesis scene (24 triangles)",
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores ({info['platform']}); "
        f"jax {info['jax']}, jaxlib {info.get('jaxlib')}, numpy {info['numpy']}, "
        f"open3d {info.get('open3d', 'not installed')}; {info['date']}; load average "
        f"{info['load_average_1min']:.1f} at the start (the machine is shared).",
        "",
        "Generated by `benchmarks/bench_raycast.py`. Rays from the origin over a panned "
        "Hokuyo fan. All implementations at one size are timed round robin, one run each a "
        "round, so that load from other jobs on the shared machine falls on all alike; "
        "steady state is the best round (`repeats` rounds; NumPy fewer at 1e6). `first "
        "call` includes compilation. Ratios are against the NumPy float64 Möller–Trumbore "
        "and Open3D Embree (float32, multi-threaded) measured in the same run at the same "
        "number of rays. `jax-raycast` returns the full `Hits` (range, triangle, incidence, "
        "point, normal, hit); `jax-raycast-rti` only range, triangle and incidence (what "
        "the simulator consumes; XLA drops the rest); `jax-cast_scene` the full `SceneHits` "
        "with the cube posed by a 4x4 pose (one pose a trajectory in the 64x batch). "
        "Open3D returns t_hit, ids, uvs and normals.",
        "",
        "| implementation | dtype | layout | rays | first call (s) | steady (ms) | rays/s "
        "| x NumPy | x Open3D |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in records:
        if r["section"] != "sizes":
            continue
        first = "" if r["first_call_s"] is None else f"{r['first_call_s']:.2f}"
        xn = "" if r.get("x_numpy") is None else f"{r['x_numpy']:.1f}"
        xo = "" if r.get("x_open3d") is None else f"{r['x_open3d']:.2f}"
        lines.append(
            f"| {r['impl']} | {r['dtype']} | {r['layout']} | {r['n_rays']} | {first} | "
            f"{r['best_s'] * 1e3:.3f} | {r['rays_per_s']:.3e} | {xn} | {xo} |"
        )
    lines += [
        "",
        "Targets (issue 3): at least 1.0x Open3D at 1e5 and 1e6 rays and at least 8x NumPy.",
        "",
        "| implementation | dtype | layout | rays | >= 1.0x Open3D | >= 8x NumPy |",
        "|---|---|---|---:|---|---|",
    ]
    for r in records:
        if (
            r["impl"].startswith("jax")
            and r["section"] == "sizes"
            and r["n_rays"] >= 10**5 - N_TRAJ
        ):
            o3 = "n/a" if r.get("x_open3d") is None else ("yes" if r["x_open3d"] >= 1 else "no")
            xn = "n/a" if r.get("x_numpy") is None else ("yes" if r["x_numpy"] >= 8 else "no")
            lines.append(
                f"| {r['impl']} | {r['dtype']} | {r['layout']} | {r['n_rays']} | {o3} | {xn} |"
            )
    lines += render_counts(records)
    lines += ["", "Agreement checks (metres; fraction of rays for mismatches):", ""]
    lines += [f"- `{k}`: {v:.3g}" for k, v in checks.items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
