"""The ``train`` command: train the compact correspondence model on synthetic renders.

``train_command(args)`` reads these ``argparse.Namespace`` fields (see
:func:`add_train_arguments` for the exact parser arguments):

- ``dataset`` (Path or None: the sample scenes), ``split`` (str or None): objects to train on;
- ``out`` (Path or None): weights file (default ``<dataset>/correspondence_model.pt``);
  the resumable training checkpoint is ``<out>.ckpt``;
- ``resume`` (bool): continue from ``<out>.ckpt``;
- ``steps``, ``batch_size``, ``lr``, ``lr_keys``, ``res``, ``seed``, ``save_every``, ``val_every``,
  ``val_size``, ``pool_size``, ``render_per_step`` (numbers; None = default);
- ``threads`` (int): torch threads (default 1, leaving cores to others);
- ``max_minutes`` (float or None): stop and save after this much wall time;
- ``log`` (Path or None): also append progress lines to this file.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from episurf_viz.paths import sample_scenes_path


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The ``train`` sub-command's arguments (``--dataset`` / ``--split`` included)."""
    from core.train_config import TrainConfig

    d = TrainConfig()
    p.add_argument("--dataset", type=Path, default=None, help="BOP dataset (default: samples)")
    p.add_argument("--split", default=None, help="split folder (default: test, test_primesense)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="weights file (default: <dataset>/correspondence_model.pt); checkpoint: <out>.ckpt",
    )
    p.add_argument("--resume", action="store_true", help="continue from <out>.ckpt")
    p.add_argument("--steps", type=int, default=None, help=f"training steps ({d.steps})")
    p.add_argument("--batch-size", type=int, default=None, help=f"crops per step ({d.batch_size})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate ({d.lr})")
    p.add_argument(
        "--lr-keys",
        type=float,
        default=None,
        help=f"peak learning rate of the key models ({d.lr_keys})",
    )
    p.add_argument("--res", type=int, default=None, help=f"network resolution, px ({d.res})")
    p.add_argument("--seed", type=int, default=None, help=f"seed ({d.seed})")
    p.add_argument(
        "--save-every", type=int, default=None, help=f"checkpoint interval ({d.save_every})"
    )
    p.add_argument(
        "--val-every", type=int, default=None, help=f"validation interval ({d.val_every})"
    )
    p.add_argument("--val-size", type=int, default=None, help=f"held-out crops ({d.val_size})")
    p.add_argument(
        "--pool-size", type=int, default=None, help=f"rendered samples reused ({d.pool_size})"
    )
    p.add_argument(
        "--render-per-step",
        type=int,
        default=None,
        help=f"new renders per step ({d.render_per_step})",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    p.add_argument(
        "--max-minutes", type=float, default=None, help="stop and save after this wall time"
    )
    p.add_argument("--log", type=Path, default=None, help="append progress lines to this file")


_FIELDS = (
    "steps",
    "batch_size",
    "lr",
    "lr_keys",
    "res",
    "seed",
    "save_every",
    "val_every",
    "val_size",
    "pool_size",
    "render_per_step",
)


def train_command(args: argparse.Namespace) -> int:
    """Run training as the ``train`` command does (see the module docstring)."""
    threads = int(getattr(args, "threads", 1) or 1)
    os.environ.setdefault("LP_NUM_THREADS", str(threads))  # Mesa's software rasteriser
    import torch
    from tqdm import tqdm

    from core.bop import BopDataset
    from core.training import TrainConfig, TrainEvent, train

    torch.set_num_threads(threads)
    dataset = BopDataset(getattr(args, "dataset", None) or sample_scenes_path(), args.split)
    out = getattr(args, "out", None) or (dataset.root / "correspondence_model.pt")
    cfg = TrainConfig()
    for name in _FIELDS:
        v = getattr(args, name, None)
        if v is not None:
            setattr(cfg, name, v)
    log_path = getattr(args, "log", None)
    bar = tqdm(total=cfg.steps, desc="train", unit="step", dynamic_ncols=True)

    def log(line: str) -> None:
        tqdm.write(line)
        if log_path is not None:
            with open(log_path, "a") as f:
                f.write(f"{time.strftime('%H:%M:%S')} {line}\n")

    def progress(e: TrainEvent) -> None:
        if e.kind == "step":
            bar.total = e.total
            bar.n = e.step
            s = e.stats
            bar.set_postfix(
                loss=f"{s['loss']:.3f}", nce=f"{s['nce']:.3f}", bce=f"{s['bce']:.3f}", refresh=False
            )
            bar.refresh()
            if log_path is not None and e.step % 25 == 0:
                with open(log_path, "a") as f:
                    f.write(
                        f"{time.strftime('%H:%M:%S')} step {e.step}/{e.total} loss {s['loss']:.4f} "
                        f"nce {s['nce']:.4f} bce {s['bce']:.4f} aux {s['aux']:.4f} "
                        f"lr {s['lr']:.2e} "
                        f"{s['s_per_step']:.2f} s/step\n"
                    )
        elif e.kind == "val":
            s = e.stats
            log(
                f"val @ {e.step}: log-likelihood {s['ll']:.3f}, mode error median "
                f"{100 * s['mode_err']:.1f} % of the diameter ({100 * s['mode_within_10pct']:.0f} "
                f"% within 10 %), mask IoU {s['mask_iou']:.3f}"
            )
        elif e.kind == "info":
            log(f"[{e.step}] {e.message}")

    try:
        state = train(
            dataset,
            out,
            cfg,
            resume=bool(getattr(args, "resume", False)),
            progress=progress,
            max_minutes=getattr(args, "max_minutes", None),
        )
    finally:
        bar.close()
    size = Path(out).stat().st_size / 1e6
    log(f"wrote {out} ({size:.1f} MB) after {state['step']} steps")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m episurf_viz.train``)."""
    p = argparse.ArgumentParser(prog="episurf-viz train", description=__doc__.splitlines()[0])
    add_train_arguments(p)
    return train_command(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
