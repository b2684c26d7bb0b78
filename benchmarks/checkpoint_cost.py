"""Cost of a verified checkpoint (encode, torch.save, sha256, two atomic fsynced writes) and of a
verified load, for the Hopper-v5 preset's state (64-64 policy and value networks, 8 envs).

    PYTHONPATH=src python benchmarks/checkpoint_cost.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import optexp
from optexp.run.checkpoint import list_checkpoints, load_latest, save_checkpoint


def main(n: int = 20) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "hopper"
        optexp.train(env="Hopper-v5", iters=1, out=str(run), progress=False)
        state = load_latest(run).state
        t0 = time.perf_counter()
        for k in range(n):
            save_checkpoint(run, 100 + k, state, keep=3)
        t1 = time.perf_counter()
        for _ in range(n):
            load_latest(run)
        t2 = time.perf_counter()
        size = list_checkpoints(run)[0].stat().st_size
        print(
            f"checkpoint {size} bytes; save {(t1 - t0) / n * 1e3:.1f} ms; "
            f"verified load {(t2 - t1) / n * 1e3:.1f} ms"
        )


if __name__ == "__main__":
    main()
