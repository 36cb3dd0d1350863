"""How well does the in-context Jacobian of N probe clips name the camera? (issue 17)

For each probe pool of a run at one camera setting (one pool per training azimuth), the
frozen encoder's keypoint motions are fit on the clips' commanded translations
(``icwm.models.calibration.context_jacobian``, per keypoint [3, 2]). The fit on the first
``--clips`` clips of a pool is its centre; fits on random N-clip draws are named by the
nearest centre. Prints, per N, the accuracy (chance 1 / views) and the draws' error
relative to the centre's size. Measured 2026-12-16 on runs/science (nominal camera, 8
azimuths, 300 clips per pool): N=5 0.76 / 1.01, N=10 0.89 / 0.69, N=16 0.97 / 0.53.

    python benchmarks/jacobian_identifies_view.py --run runs/science
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from icwm.data.store import EpisodeStore
from icwm.models.calibration import context_jacobian
from icwm.models.config import ModelConfig
from icwm.models.encoders import RGBEncoder
from icwm.models.small_config import SmallBackboneConfig


def pool_motions(run: Path, setting: str, clips: int) -> dict[str, tuple[torch.Tensor, ...]]:
    """{pool key: (feature motion [M, F], summed commands [M, 6])} of the pools at ``setting``."""
    store = EpisodeStore(run / "dataset")
    small = SmallBackboneConfig()
    encoder = RGBEncoder(ModelConfig(obs_mode="rgb", image_size=64, small=small))
    encoder.load_state_dict(load_file(str(run / "encoder" / "encoder.safetensors")))
    encoder.eval()
    out = {}
    for key in (k for k in store.probe_keys("random") if setting in k):
        pool = store.read_probes("random", key)
        with torch.no_grad():
            start = encoder(torch.from_numpy(np.moveaxis(pool.start_obs[:clips], -1, 1)))
            end = encoder(torch.from_numpy(np.moveaxis(pool.end_obs[:clips], -1, 1)))
        moves = torch.from_numpy(pool.actions[:clips, :, :6].sum(1))
        out[key] = (end - start, moves)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=Path("runs/science"))
    ap.add_argument("--setting", default="el35.00_d1.300_fov45.0", help="pool keys containing it")
    ap.add_argument("--clips", type=int, default=300, help="clips per pool read")
    ap.add_argument("--draws", type=int, default=60)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 16])
    ap.add_argument("--ridge", type=float, default=0.1)
    args = ap.parse_args()
    pools = pool_motions(args.run, args.setting, args.clips)
    if len(pools) < 2:
        raise SystemExit(f"need >= 2 probe pools matching {args.setting!r} in {args.run}")
    points = SmallBackboneConfig().spatial_keypoints
    fit = lambda m, u: context_jacobian(  # noqa: E731
        m[None], u[None], torch.ones(1, len(m), dtype=torch.bool), points, args.ridge
    )[0].flatten()
    centres = torch.stack([fit(m, u) for m, u in pools.values()])
    rng = np.random.default_rng(0)
    print(f"{len(pools)} views, chance {1 / len(pools):.3f}")
    for n in args.sizes:
        hits, errors = [], []
        for view, (m, u) in enumerate(pools.values()):
            for _ in range(args.draws):
                pick = torch.from_numpy(rng.choice(len(m), n, replace=False))
                est = fit(m[pick], u[pick])
                hits.append(int(((centres - est) ** 2).sum(1).argmin()) == view)
                errors.append(float((est - centres[view]).norm() / centres[view].norm()))
        print(f"N={n:3d}: view named {np.mean(hits):.2f}, relative error {np.mean(errors):.2f}")


if __name__ == "__main__":
    main()
