"""ms per inference step for MV and ICWM N=3/5, with and without the context cache.

    python benchmarks/bench_model_latency.py [--obs-mode keypoints] [--rounds 50]

The same as ``icwm bench latency``; see ``icwm.models.commands`` for the modes.
"""

import tyro

from icwm.models.commands import BenchLatencyConfig, bench_latency

if __name__ == "__main__":
    bench_latency(tyro.cli(BenchLatencyConfig))
