"""Is training bit-for-bit repeatable on this machine? (issue 17, reproducibility)

Pretrains the preset's encoder and trains one run on it for a few steps, twice, from a
pipeline folder's stored data, and prints a digest of each pair of weight files: equal
digests mean the same command on the same machine gives the same model.

    python benchmarks/train_determinism.py --run-dir runs/sci-jitp-b \
        --azimuth-offsets 0 -7 7 3.5 -3.5 --encoder-threads 2

(``--preset science-camera`` has those offsets already.) Rerun 2026-12-24 with
``--run-dir runs/sci-nc --preset science-camera --steps 5``: encoder 349120c50d6b5361 and
icwm run bcd17bb851d82ed5 both tries (load 1-2).

Measured 2026-12-23 on the 2-core machine (runs/sci-jitp-b, the science preset's folder
with those offsets; idle, load 1-2; the command above): encoder 831586729d78e021 both
tries, icwm run c261d35806505f61 both tries (30 steps each; encoder at 2 torch threads,
the run at 1). The digests are of this machine and these settings, not constants.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import tempfile
from pathlib import Path

from icwm.models.config import VARIANTS
from icwm.pipeline.jobs import encoder_config, train_config
from icwm.pipeline.layout import Layout
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.steps import train
from icwm.train.pretrain import pretrain_encoder
from icwm.train.threads import torch_threads


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    files = sorted(folder.rglob("*.pt")) + sorted(folder.rglob("*.safetensors"))
    if not files:
        raise SystemExit(f"no weight files under {folder}")
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run-dir", type=Path, required=True, help="a pipeline folder with data")
    ap.add_argument("--preset", default="science", choices=sorted(PRESETS))
    ap.add_argument("--azimuth-offsets", type=float, nargs="*", default=())
    ap.add_argument("--variant", default="icwm", choices=VARIANTS)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--encoder-threads", type=int, default=2)
    ap.add_argument("--train-threads", type=int, default=1)
    args = ap.parse_args()

    cfg = PRESETS[args.preset]
    if args.azimuth_offsets:
        offsets = tuple(args.azimuth_offsets)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, azimuth_offsets=offsets))
    lay = Layout(args.run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(2):
            enc = dataclasses.replace(
                encoder_config(cfg, lay), out=f"{tmp}/enc{i}", steps=args.steps
            )
            with torch_threads(args.encoder_threads):
                pretrain_encoder(enc)
            run = dataclasses.replace(
                train_config(cfg, lay, args.variant, 0), out=f"{tmp}/run{i}", steps=args.steps,
                encoder_init=f"{tmp}/enc{i}",
            )  # fmt: skip
            train(run, args.train_threads)
            enc_d, run_d = digest(Path(f"{tmp}/enc{i}")), digest(Path(f"{tmp}/run{i}"))
            print(f"try {i}: encoder {enc_d}  {args.variant} run {run_d}", flush=True)


if __name__ == "__main__":
    main()
