"""Can one observation reveal the camera azimuth? (the premise of the MV baseline)

MV is a context-free baseline only if a single frame does not tell the viewpoint. This
trains a small MLP to classify the rendered azimuth from the first frame's keypoints of
each episode (all keypoints, objects only, TCP only) and prints the accuracy on held-out
episodes against chance. Measured 2026-12-13, 8 training views, 1000 demos per reach task
with an 8 cm start spread: default ``box`` layout (runs/keypoints2) 0.635 with all
keypoints, 0.565 from the objects alone, 0.195 from the TCP alone (chance 0.125) -- the
box is longer in y than in x and cut by the distance to the base, so the layout's
orientation in the image gives the azimuth away; ``disc`` layout 0.162 / 0.200 / 0.127.

    python benchmarks/azimuth_from_one_frame.py --dataset runs/keypoints/dataset
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from icwm.data.frames import FrameReader
from icwm.data.store import EpisodeStore


def first_frames(path: str, every: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """(keypoints [M, K*2], view index [M], episode index [M], number of views) of every
    ``every``-th episode."""
    store = EpisodeStore(path)
    episodes = store.episode_ids()[::every]
    keys = sorted(store.view_keys(episodes[0]))
    reader = FrameReader(store, "keypoints", episodes)
    x, y, ep = [], [], []
    for i, e in enumerate(episodes):
        for v, k in enumerate(keys):
            if store.has_view(e, k):
                x.append(reader.frame(e, k, 0).reshape(-1))
                y.append(v)
                ep.append(i)
    x_t = torch.tensor(np.array(x), dtype=torch.float32)
    return x_t, torch.tensor(y), torch.tensor(ep), len(keys)


def held_out_accuracy(
    x: torch.Tensor, y: torch.Tensor, episode: torch.Tensor, n_classes: int, steps: int
) -> float:
    """Accuracy on the frames of held-out *episodes* (every 5th): a layout seen from other
    views in training must not help (splitting frames at random let the MLP match a
    layout across its views: 61 % vs 12 % by episode on the disc layout, measured)."""
    g = torch.Generator().manual_seed(0)
    held = episode % 5 == 0
    train, test = torch.nonzero(~held).flatten(), torch.nonzero(held).flatten()
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 128), torch.nn.GELU(),
        torch.nn.Linear(128, 128), torch.nn.GELU(), torch.nn.Linear(128, n_classes),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    for _ in range(steps):
        idx = train[torch.randint(len(train), (256,), generator=g)]
        loss = torch.nn.functional.cross_entropy(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float((net(x[test]).argmax(1) == y[test]).float().mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="an icwm dataset rendered as keypoints")
    p.add_argument("--every", type=int, default=4, help="use every n-th episode")
    p.add_argument("--steps", type=int, default=1500)
    a = p.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    x, y, episode, n = first_frames(a.dataset, a.every)
    print(f"{len(x)} first frames from {n} views (chance {1 / n:.3f})")
    for name, cols in (("all keypoints", slice(None)), ("objects only", slice(2, None)),
                       ("TCP only", slice(0, 2))):  # fmt: skip
        acc = held_out_accuracy(x[:, cols], y, episode, n, a.steps)
        print(f"{name:>14}: held-out azimuth accuracy {acc:.3f}")


if __name__ == "__main__":
    main()
