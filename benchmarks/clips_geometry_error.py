"""How well do the clips' geometry and a TCP detector name the camera? (issue 17)

For every probe pool of a dataset recorded with keypoints (``icwm data probe --modes
both``), draws N clips at random (100 draws) and prints the azimuth and elevation errors
of ``orbit_view_from_clips`` read from the simulator's true TCP points and, with
``--tcp-detector``, from the detector's, beside the detector's point and motion errors in
pixels; with a detector that has a distance calibration, the distance error too (the
fovy taken as the nominal 45 degrees, as the learned estimate reads it at these views).
The pools' views need not be training views: that is the point.

    icwm data probe --path runs/geo/dataset --azimuths 90,120,135,225 --n-probes 200 \\
        --probes-per-scene 5 --image-size 64 --modes both --task reach_red_block
    python benchmarks/clips_geometry_error.py --data runs/geo/dataset \\
        --tcp-detector runs/sci-nc/tcp_detector --n-context 5 16
    # the shifted cameras of the benchmark, at two training azimuths
    for s in "--elevation-deg 20" "--elevation-deg 50" "--distance 1.0" "--distance 1.6"; do
        icwm data probe --path runs/shiftgeo/dataset --azimuths 60,240 --n-probes 200 \
            --probes-per-scene 5 --image-size 64 --modes both --task reach_red_block $s
    done

    # the detector's clips read twice, without those over 3 medians off (the preset's)
    python benchmarks/clips_geometry_error.py --data runs/shiftgeo/dataset \
        --tcp-detector runs/sgeo-fresh/tcp_detector --n-context 20 --outliers 3

(A fresh dataset needs its `icwm_dataset.json`: copy the run's and drop its
`probe/random` settings.) Measured 2026-12-24 in docs/science.md ("The clips' geometry"
and "The whole probe pool, and the elevation and distance too", with --n-context 5 20).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--tcp-detector", type=Path, default=None)
    ap.add_argument("--n-context", type=int, nargs="+", default=[5])
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--strategy", default="random")
    ap.add_argument(
        "--outliers", type=float, default=0.0,
        help="also read the detector's clips twice, without those this many medians off",
    )  # fmt: skip
    args = ap.parse_args()

    from icwm.data.store import EpisodeStore
    from icwm.models.clip_geometry import TcpDetector, orbit_view_from_clips
    from icwm.models.ray_estimate import NOMINAL_FOVY_DEG

    torch.set_num_threads(1)
    store = EpisodeStore(args.data)
    detector = TcpDetector.load(args.tcp_detector) if args.tcp_detector else None
    rng = np.random.default_rng(0)
    for key in store.probe_keys(args.strategy):
        kp = store.read_probes(args.strategy, key, "keypoints")
        cam = kp.psi["camera"]
        fovy = torch.full((args.draws,), math.radians(cam["fovy_deg"]))
        moves = np.asarray(kp.actions)[:, :, :3].sum(1)
        sources = {"true": (np.asarray(kp.start_obs)[:, 0], np.asarray(kp.end_obs)[:, 0])}
        line = key[:24]
        if detector is not None:
            rgb = store.read_probes(args.strategy, key, "rgb")
            as_t = lambda im: torch.from_numpy(np.ascontiguousarray(np.moveaxis(im, -1, 1)))  # noqa: E731
            s = detector.points(as_t(rgb.start_obs)).numpy()
            e = detector.points(as_t(rgb.end_obs)).numpy()
            ts, te = sources["true"]
            px = np.abs(s - ts).mean() * 32
            motion = np.abs((e - s) - (te - ts)).mean() * 32
            line += f"  detector: point {px:.2f} px, motion {motion:.2f} px"
            line += f" (true motion {np.abs(te - ts).mean() * 32:.2f} px)"
            sources["detector"] = (s, e)
            if args.outliers:
                sources[f"twice {args.outliers:g}"] = (s, e)
        print(line, flush=True)
        for n in args.n_context:
            for name, (s, e) in sources.items():
                pick = np.stack([rng.choice(len(s), n, replace=False) for _ in range(args.draws)])
                t = lambda a: torch.from_numpy(a[pick]).float()  # noqa: E731, B023
                factor = args.outliers if name.startswith("twice") else 0.0
                view = orbit_view_from_clips(
                    t(s), t(e - s), t(moves), torch.ones(args.draws, n, dtype=torch.bool), fovy,
                    outlier_factor=factor,
                )  # fmt: skip
                err = (np.degrees(view.azimuth.numpy()) - cam["azimuth_deg"] + 180) % 360 - 180
                el_err = np.degrees(view.elevation.numpy()) - cam["elevation_deg"]
                line = (
                    f"  N={n:2d} {name:8s} azimuth error {np.abs(err).mean():5.1f} deg "
                    f"(median signed {np.median(err):+5.1f}), elevation "
                    f"{np.abs(el_err).mean():4.1f} deg ({np.median(el_err):+5.1f})"
                )
                calibration = detector.distance_calibration if detector is not None else None
                if name != "true" and calibration is not None:
                    reach, offset = calibration.terms(view)
                    read = reach.numpy() / math.tan(math.radians(NOMINAL_FOVY_DEG) / 2)
                    d_err = read + offset.numpy() - cam["distance"]
                    line += f", distance {np.abs(d_err).mean():.3f} m ({np.median(d_err):+.3f})"
                print(line, flush=True)


if __name__ == "__main__":
    main()
