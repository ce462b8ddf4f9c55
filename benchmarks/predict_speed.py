"""How fast a run predicts photos: one photo after the model is loaded, and a folder's photos per second.

    python benchmarks/predict_speed.py --run RUN --photos DIR [--limit 32] [--repeat 5]
        [--threads 1|none] [--pose-threads 1|none] [--out FILE.json]

Times, in one process: importing nvsm, loading the run (:func:`nvsm.load_run`), the first photo
(which also builds the estimator: the rasterised initial grid and, on the CPU, the OpenGL context),
then ``--repeat`` more predictions of that photo (``run.predict``, the whole image as the box unless
``--box`` is given; median wall and CPU seconds, user + system of this process), and the first
``--limit`` images of the folder through :func:`nvsm.predict.predict_jobs` (what ``nvsm predict DIR``
runs: batched through the backbone; photos per second). Prints one JSON object, with the torch thread
count and the machine's load average at the start and the end (compare runs on a shared machine as
ratios): ``--threads none --pose-threads none`` leaves the backbone and the render-and-compare on
torch's thread setting, as before :attr:`nvsm.api.LoadedRun.threads` and
:attr:`nvsm.pose.PoseConfig.threads` existed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


def _threads(text: str) -> int | None:
    return None if text.lower() == "none" else int(text)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="a run folder or its model.pt")
    ap.add_argument("--photos", required=True, help="a folder of photos (sorted by name; the first is 'one photo')")
    ap.add_argument("--box", type=float, nargs=4, default=None, metavar=("X0", "Y0", "X1", "Y1"))
    ap.add_argument("--limit", type=int, default=32, help="photos of the folder measurement")
    ap.add_argument("--repeat", type=int, default=5, help="timed predictions of the one photo")
    ap.add_argument("--pose-threads", type=_threads, default=1, help="PoseConfig.threads: a count or 'none'")
    ap.add_argument("--threads", type=_threads, default=1, help="LoadedRun.threads (the backbone): a count or 'none'")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)

    t = time.perf_counter()
    import torch

    import nvsm
    from nvsm.io import json_text, write_json
    from nvsm.predict import jobs_from_paths, predict_jobs

    import_s = time.perf_counter() - t
    load0 = os.getloadavg()
    t = time.perf_counter()
    run = nvsm.load_run(args.run)
    load_s = time.perf_counter() - t
    run.pose_config.threads = args.pose_threads
    run.threads = args.threads
    jobs = jobs_from_paths([args.photos], args.box)[: max(1, args.limit)]
    photo = jobs[0].image
    t = time.perf_counter()
    run.predict(photo, args.box)
    first_s = time.perf_counter() - t
    walls, cpus = [], []
    for _ in range(max(1, args.repeat)):
        t, c = time.perf_counter(), _cpu()
        run.predict(photo, args.box)
        walls.append(time.perf_counter() - t)
        cpus.append(_cpu() - c)
    t, c = time.perf_counter(), _cpu()
    records = predict_jobs(run, jobs, progress=False)
    folder_s, folder_cpu = time.perf_counter() - t, _cpu() - c
    out = {
        "benchmark": "predict_speed",
        "run": args.run,
        "photos": args.photos,
        "one_photo": str(photo),
        "pose_threads": args.pose_threads,
        "threads": args.threads,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "import_s": round(import_s, 3),
        "load_s": round(load_s, 3),
        "first_photo_s": round(first_s, 3),
        "photo_s_median": round(statistics.median(walls), 4),
        "photo_s_all": [round(w, 4) for w in walls],
        "photo_cpu_s_median": round(statistics.median(cpus), 4),
        "folder_photos": len(jobs),
        "folder_errors": sum("error" in r for r in records),
        "folder_photos_per_s": round(len(jobs) / folder_s, 3),
        "folder_cpu_s_per_photo": round(folder_cpu / len(jobs), 4),
    }
    print(json_text(out, indent=2))
    if args.out:
        write_json(args.out, out, "benchmark results")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
