"""Frames per second of the synthetic BOP generator (``tvpose synth``) per backend.

Measures the *full* generator (scene sampling, rendering with silhouettes, BOP visibility, PNG
encoding, file and JSON writes) at 640x480 with 3-6 demo objects per image:

* steady-state throughput: ``N`` images added to a warmed-up dataset by resuming it, minus the
  fixed cost of a call that has nothing to render (start-up, models, workers);
* a per-stage profile of one process (GL and raycast), to show where the time goes.

The machine's load average is recorded with the numbers: on a shared machine, other processes
take CPU from llvmpipe and from the encoders.

Run::

    python benchmarks/render_speed.py                  # both backends, workers 1 and 2
    python benchmarks/render_speed.py --gl-images 60 --raycast-images 20 --repeats 3

Writes ``benchmarks/results/render_speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from torchvision_pose.render import demo_meshes, generate_bop_dataset
from torchvision_pose.render.backends import RenderMesh, create_renderer
from torchvision_pose.render.scenes import SAMPLERS, SceneObject
from torchvision_pose.render.synth import _write_image_files


WIDTH, HEIGHT = 640, 480
K = [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]]
OBJECTS = (3, 6)


def _cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _gl_available() -> bool:
    try:
        create_renderer([demo_meshes(["can"])[0]], "gl").close()
        return True
    except Exception:
        return False


def throughput(backend: str, workers: int, n: int, image_format: str, warm: int = 3) -> dict:
    """Steady-state images/s of generate_bop_dataset (resume of a warmed-up dataset)."""
    meshes = demo_meshes()
    tmp = Path(tempfile.mkdtemp(prefix="tvpose_bench_"))
    kw = dict(K=K, width=WIDTH, height=HEIGHT, objects_per_image=OBJECTS, seed=0, backend=backend,
              workers=workers, progress=False, image_format=image_format)
    try:
        t0 = time.perf_counter()
        generate_bop_dataset(tmp, meshes, num_images=warm, **kw)
        cold = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), _cpu_seconds()
        r = generate_bop_dataset(tmp, meshes, num_images=warm + n, **kw)
        t_run, cpu_run = time.perf_counter() - t0, _cpu_seconds() - c0
        t0 = time.perf_counter()
        generate_bop_dataset(tmp, meshes, num_images=warm + n, **kw)  # nothing left: fixed cost only
        t_fixed = time.perf_counter() - t0
        if r.num_rendered != n:
            raise RuntimeError(f"expected {n} new images, rendered {r.num_rendered}")
        steady = t_run - t_fixed
        out = {
            "backend": r.backend, "workers": workers, "image_format": image_format, "images": n,
            "fps": n / steady, "seconds": steady, "fixed_cost_s": t_fixed, "first_call_s": cold,
        }
        if workers == 1:
            # CPU time of this process and all its threads (llvmpipe, encoders): what an image
            # costs whatever the other processes of the machine take
            out["cpu_ms_per_image"] = 1000 * cpu_run / n
            out["fps_if_all_cores_free"] = min(os.cpu_count() or 1, 2) / (cpu_run / n)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def stage_profile(backend: str, n: int) -> dict:
    """Mean milliseconds per image of each stage, in one process, synchronous writes."""
    meshes = demo_meshes()
    objects = [SceneObject.from_mesh(m) for m in meshes]
    renderer = create_renderer([RenderMesh.from_trimesh(m) for m in meshes], backend)
    Kn = np.asarray(K)
    jj, ii = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    ray_norm = np.sqrt(((ii - Kn[0, 2]) / Kn[0, 0]) ** 2 + ((jj - Kn[1, 2]) / Kn[1, 1]) ** 2 + 1).astype(np.float32)
    times: dict[str, list[float]] = {"sample": [], "render": [], "silhouettes": [], "visibility + write": []}
    enc: dict[str, list[float]] = {"rgb png": [], "rgb jpg": [], "depth png": [], "one mask png": []}
    tmp = Path(tempfile.mkdtemp(prefix="tvpose_bench_"))
    try:
        for i in range(n + 1):
            rng = np.random.default_rng(np.random.SeedSequence([0, i]))
            t0 = time.perf_counter()
            scene = SAMPLERS["tabletop"](rng, objects, Kn, WIDTH, HEIGHT, num_objects=int(rng.integers(3, 7)))
            t1 = time.perf_counter()
            renderer.render(scene)
            t2 = time.perf_counter()
            out = renderer.render(scene, silhouettes=True)
            t3 = time.perf_counter()
            _write_image_files(tmp, i, scene, out, list(range(1, len(scene.object_indices) + 1)),
                               ray_norm=ray_norm, depth_scale=0.1, visib_delta=0.015)
            t4 = time.perf_counter()
            if i == 0:
                continue  # warm-up (shader compilation, first texture upload)
            times["sample"].append(t1 - t0)
            times["render"].append(t2 - t1)
            times["silhouettes"].append((t3 - t2) - (t2 - t1))
            times["visibility + write"].append(t4 - t3)
            bgr = cv2.cvtColor(out.rgb, cv2.COLOR_RGB2BGR)
            depth = np.rint(out.depth_m * 1e4).astype(np.uint16)
            mask = (out.instance == 1).astype(np.uint8) * 255
            for name, fn in (
                ("rgb png", lambda: cv2.imencode(".png", bgr)),
                ("rgb jpg", lambda: cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])),
                ("depth png", lambda: cv2.imencode(".png", depth)),
                ("one mask png", lambda: cv2.imencode(".png", mask)),
            ):
                t0 = time.perf_counter()
                fn()
                enc[name].append(time.perf_counter() - t0)
    finally:
        renderer.close()
        shutil.rmtree(tmp, ignore_errors=True)
    ms = {k: 1000 * statistics.mean(v) for k, v in times.items()}
    ms["total"] = sum(ms.values())
    return {"backend": backend, "images": n, "ms_per_image": ms,
            "encode_ms": {k: 1000 * statistics.mean(v) for k, v in enc.items()}}



def _code_state() -> dict:
    # Imported here, not at the top: the generator's worker processes re-import this script, and
    # speed.py's imports (torchvision's detection models) would land in the timed window.
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from speed import _git

    return _git(exclude=[":(exclude)benchmarks/results"])

def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--gl-images", type=int, default=40)
    p.add_argument("--raycast-images", type=int, default=12)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = p.parse_args()

    backends = (["gl"] if _gl_available() else []) + ["raycast"]
    load_before = os.getloadavg()
    runs = []
    for backend in backends:
        n = args.gl_images if backend == "gl" else args.raycast_images
        configs = [(w, "png") for w in args.workers] + ([(w, "jpg") for w in args.workers] if backend == "gl" else [])
        for workers, fmt in configs:
            reps = [throughput(backend, workers, n, fmt) for _ in range(args.repeats)]
            best = max(reps, key=lambda r: r["fps"])
            best["fps_all_repeats"] = [round(r["fps"], 2) for r in reps]
            runs.append(best)
            cpu = (f", {best['cpu_ms_per_image']:.0f} CPU-ms/image -> {best['fps_if_all_cores_free']:.1f} images/s "
                   "on 2 free cores" if "cpu_ms_per_image" in best else "")
            print(f"{backend:8s} workers={workers} rgb={fmt}: {best['fps']:.1f} images/s "
                  f"(repeats {best['fps_all_repeats']}, fixed cost {best['fixed_cost_s']:.1f} s{cpu})", flush=True)
    # best of `repeats` (the least disturbed by other processes)
    profiles = [min((stage_profile(b, 10 if b == "gl" else 4) for _ in range(args.repeats)),
                    key=lambda p: p["ms_per_image"]["total"]) for b in backends]
    for prof in profiles:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in prof["ms_per_image"].items())
        enc = ", ".join(f"{k} {v:.1f}" for k, v in prof["encode_ms"].items())
        print(f"{prof['backend']:8s} ms/image: {stages}  | encoders: {enc}")
    load_after = os.getloadavg()

    result = {
        "what": "tvpose synth, full generator, 640x480, 3-6 demo objects per image, tabletop sampler",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in load_after]},
        "git": _code_state(),
        "targets_fps": {"gl": 20, "raycast": 5},
        "throughput": runs,
        "stage_profile": profiles,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "render_speed.json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [
        "# Render speed (`benchmarks/render_speed.py`)", "",
        f"Commit `{result['git']['commit']}`" + (" (with uncommitted changes)" if result["git"]["dirty"] else "")
        + ".", "",
        f"{result['what']}; {os.cpu_count()} CPUs, load average {load_before[0]:.1f} before / "
        f"{load_after[0]:.1f} after (a shared machine: other processes compete for the cores).", "",
        "| backend | workers | rgb | images/s (best) | repeats | fixed cost (s) | CPU-ms / image | images/s on 2 free cores |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in runs:
        cpu = (f"{r['cpu_ms_per_image']:.0f} | {r['fps_if_all_cores_free']:.1f}" if "cpu_ms_per_image" in r
               else "- | -")
        lines.append(f"| {r['backend']} | {r['workers']} | {r['image_format']} | {r['fps']:.1f} | "
                     f"{r['fps_all_repeats']} | {r['fixed_cost_s']:.1f} | {cpu} |")
    lines += ["", "Per-stage milliseconds per image (one process, synchronous writes, best of the repeats):", "",
              "| backend | " + " | ".join(profiles[0]["ms_per_image"]) + " |",
              "| --- |" + " --- |" * len(profiles[0]["ms_per_image"])]
    for prof in profiles:
        lines.append(f"| {prof['backend']} | " + " | ".join(f"{v:.1f}" for v in prof["ms_per_image"].values()) + " |")
    lines += ["", "CPU-ms / image counts every thread of the process (llvmpipe's rasteriser threads, the "
              "encoder threads); 'on 2 free cores' = 2000 / CPU-ms, the rate this machine would give if "
              "nothing else ran (the work is spread over llvmpipe and encoder threads and over workers).",
              "", "Encoders alone (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in profiles[0]["encode_ms"].items()), ""]
    (out / "render_speed.md").write_text("\n".join(lines))
    print(f"wrote {out / 'render_speed.json'} and {out / 'render_speed.md'}")


if __name__ == "__main__":
    main()
