"""Keep the long run's newest checkpoint as the smallest folder that
continues it: its weights as a preset folder (about 10 MB), which
``--init-weights`` reads on any machine, replacing the one kept before.

    python -m benchmarks.five_scenes.keep_checkpoint --run-dir runs/pilot_B \\
        --out benchmarks/five_scenes/checkpoint

It keeps the weights and BN statistics; it loses RMSprop's accumulators
(rho 0.9: about ten steps of memory) and the batch stream's position, so a
continuation from it draws with another ``--seed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
from pathlib import Path

WHAT = "the five-scene run's latest weights (not a bundled preset), to continue from"


def cpu_description() -> str:
    """``N-core <model name>`` of this machine."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core {name}"


def metadata(cfg, state, earlier: dict | None) -> dict:
    """metadata.json of the kept folder: what it is, the steps done in all
    (the run's plus those of the folder it started from), its data and labels."""
    from epi_orm_keras import teacher

    done = state.step + (earlier or {}).get("steps_done", 0)
    labels = [labels.provenance for labels in teacher.teacher_maps(cfg.data).values()]
    plan = cfg.plan or {"backend": cfg.backend, "precision": cfg.precision}
    return {"what": WHAT, "steps_done": done,
            "started_from": (earlier or {}).get("started_from", cfg.init_weights),
            "labels": "; ".join(["additional/antinous: ground truth", *labels]),
            "training": {"batch_size": cfg.batch_size, "lr": cfg.lr,
                         "lr_schedule": cfg.lr_schedule, "seed": cfg.seed,
                         "precision": plan["precision"], "backend": plan["backend"],
                         "bn_batches": cfg.bn_batches, "monitor": cfg.monitor,
                         "steps_per_epoch": cfg.steps_per_epoch},
            "data": dataclasses.asdict(cfg.data), "hardware": cpu_description(), "best": state.best,
            "keeps": f"the weights and BN statistics at step {done:,}",
            "loses": "RMSprop's accumulators (rho 0.9: about ten steps of memory) and the batch "
                     "stream's position (a continuation draws with another --seed)"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/five_scenes/checkpoint"))
    args = parser.parse_args(argv)
    from epi_orm_keras import backends
    from epi_orm_keras.cli import error_exit
    from epi_orm_keras.errors import EpiOrmError

    backends.select_backend(None)
    from epi_orm_keras import presets
    from epi_orm_keras.model import build_model
    from epi_orm_keras.run_folder import read_run_config, resume_point

    try:
        cfg = read_run_config(args.run_dir)
        point = resume_point(args.run_dir, print) if cfg else None
        if point is None:
            return error_exit(f"--run-dir {args.run_dir}: no run with a checkpoint")
        _, state, trained = point
        earlier = None
        if cfg.init_weights and presets.preset_folder(cfg.init_weights):
            earlier = presets.read_metadata(cfg.init_weights)
            earlier = earlier if "steps_done" in earlier else None   # a kept folder
        model = build_model(trained.model_config)            # the weights, no optimizer
        model.set_weights(trained.get_weights())
        fresh = args.out.with_name(args.out.name + ".new")
        shutil.rmtree(fresh, ignore_errors=True)
        presets.save_preset(model, fresh, metadata(cfg, state, earlier))
    except (EpiOrmError, OSError) as exc:
        return error_exit(exc)
    old = args.out.with_name(args.out.name + ".old")
    if args.out.exists():
        os.replace(args.out, old)
    os.replace(fresh, args.out)
    shutil.rmtree(old, ignore_errors=True)
    kept = json.loads((args.out / presets.METADATA_FILE).read_text())
    print(f"kept step {kept['steps_done']:,} of {args.run_dir} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
