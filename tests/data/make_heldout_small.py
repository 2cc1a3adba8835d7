"""Build ``tests/data/heldout_small.h5``: a few whole episodes of ``data/train.h5`` that the
shipped model never trained on, written with the project's ``TransitionWriter``.

    python tests/data/make_heldout_small.py [--source data/train.h5] [--episodes 6]

Episodes are the first ones the shipped model never trained on (its validation episodes,
absent from ``training_info["train_episodes"]``): each episode's scene comes from its own
seed, so they are scenes its training never saw.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from nfd_taichi.data.dataset import ARRAY_NAMES, TransitionDataset, TransitionWriter
from nfd_taichi.models import load_model

OUT = Path(__file__).with_name("heldout_small.h5")


def build(source: str, episodes: int, out: Path = OUT) -> list[int]:
    ds = TransitionDataset(source)
    seen = set(load_model().training_info["train_episodes"])
    unseen = [int(e) for e in np.unique(ds.episode) if e not in seen]
    chosen = unseen[:episodes]
    if len(chosen) < episodes:
        raise ValueError(f"only {len(chosen)} held-out episodes in {source}")
    if out.exists():
        out.unlink()
    writer = TransitionWriter(str(out), ds.meta)
    done = {int(row[0]): row for row in _done_table(source)}
    try:
        for e in chosen:
            rows = np.flatnonzero(ds.episode == e)
            arrays = {name: ds[name][rows] for name in ARRAY_NAMES}
            writer.append_episode(e, arrays, int(done[e][2]), int(done[e][3]))
    finally:
        table = writer.done_table()
        writer.finish(
            {
                "transitions": int(table[-1, 1]) if len(table) else 0,
                "episodes": len(table),
                "pushes_kept": int(table[:, 2].sum()),
                "pushes_dropped": int(table[:, 3].sum()),
                "source": str(source),
            }
        )
    return chosen


def _done_table(path: str) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        return f["episodes_done"][...]


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--source", default="data/train.h5")
    p.add_argument("--episodes", type=int, default=6)
    args = p.parse_args()
    eps = build(args.source, args.episodes)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes): episodes {eps}")
