"""``torch_threads``: a block on a set number of torch threads, the caller's count restored.

In the train layer (the lowest that runs torch for a stage), so that the stages that pin
threads share it: the TCP detector's training, the pipeline's trainings and evaluations.
A stage must not leave its count to the next one in the same process, since the thread
count changes floating-point sums and so the weights.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` torch threads (0: leave the current count), then restore."""
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
