"""Shared tiny evaluation flags for the analysis end-to-end tests."""

# One task, two held-out views, one episode each, 10 steps, 4 probes, in this process.
TINY_EVAL = ["--eval.suite", "reach_red_block", "--eval.azimuths", "45,135",
             "--eval.episodes", "1", "--eval.max-steps", "10", "--eval.n-probes", "4",
             "--eval.workers", "1"]  # fmt: skip


def csv_rows(path):
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))
