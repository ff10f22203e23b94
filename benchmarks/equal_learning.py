"""Equal learning across training paths: does a faster backend or precision
train the same network as TensorFlow fp32?

Every path starts from one ``.keras`` file of initial weights and trains
``--steps`` steps of the paper's recipe (RMSprop 1e-4, MAE, batch 128, EPIR
x8 on the training scenes with GT) for each seed of the batch order, with
antinous' bottom 128 rows held out (``--holdout-scenes antinous``) as the
real validation beside the synthetic one. Each run is a ``train.py`` run in
a process of the path's backend, resumed where it stopped.

    python -m benchmarks.equal_learning --out runs/equal --steps 2000 --seeds 0 1 2 \\
        --paths tensorflow:fp32 tensorflow:bf16 torch:bf16:on torch:fp32:on
    python -m benchmarks.equal_learning --out runs/equal --report

Each finished run's log.csv and config.json are copied into
``benchmarks/equal_learning/<run>/`` (committed), which later calls read as
done, so the measurement can be finished over several sessions; the initial
weights are rebuilt from their seed and checked against :data:`INIT_DIGEST`.

A path is ``backend:precision[:jit_compile]`` (train.py's ``--jit-compile``,
default auto). Rule (fixed before the runs): TensorFlow fp32 is the
reference; a path is exact when its mean over seeds of the last epoch's
training loss and of the held-out BadPix 0.07 both lie inside the
reference's seed-to-seed range (min..max over its seeds). Speed is
speed.py's to measure (a run's wall time here includes its validation).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from epi_orm_keras.config import MONITOR_METRIC, val_key
from epi_orm_keras.run_folder import checkpoints_by_step
from epi_orm_keras.sources import holdout_name

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = "tensorflow:fp32"
HELD_OUT = val_key(MONITOR_METRIC, holdout_name("antinous"))
INIT_SEED = 20261219
INIT_DIGEST = "0848e762554aeb1edb0c548e7ed7c226e64a79ced339cf530e794a3499c2c43a"
"""SHA-256 of the initial weights' bytes (TensorFlow 2.22, Keras 3.16, seed :data:`INIT_SEED`)."""
RECORD = ROOT / "benchmarks" / "equal_learning"
"""Where finished runs' logs are kept (committed)."""


def parse_path(path: str) -> tuple[str, str, str]:
    """``(backend, precision, jit_compile)`` of a ``backend:precision[:jit]`` path.

    Raises:
        ValueError: not of that form.
    """
    parts = path.split(":")
    if len(parts) not in (2, 3) or parts[0] not in ("tensorflow", "torch", "jax") \
            or parts[1] not in ("fp32", "bf16") or parts[2:] not in ([], ["auto"], ["on"], ["off"]):
        raise ValueError(f"path {path!r}: expected backend:precision[:auto|on|off], e.g. "
                         "torch:bf16:on")
    return parts[0], parts[1], (parts[2] if len(parts) == 3 else "auto")


def run_folder(out: Path, path: str, seed: int) -> Path:
    return out / f"{path.replace(':', '-')}-s{seed}"


def make_init(target: Path) -> None:
    """Write the shared initial weights (TensorFlow, seed :data:`INIT_SEED`).

    Raises:
        SystemExit: their digest is not :data:`INIT_DIGEST` (another TensorFlow
            or Keras draws other weights: runs would not be comparable).
    """
    if target.is_file():
        return
    code = ("import hashlib, sys, keras, numpy as np; from epi_orm_keras.model import "
            f"build_model; keras.utils.set_random_seed({INIT_SEED}); m = build_model(); "
            "h = hashlib.sha256(); [h.update(np.ascontiguousarray(w).tobytes()) "
            "for w in m.get_weights()]; m.save(sys.argv[1]); print(h.hexdigest())")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp.keras")
    done = subprocess.run([sys.executable, "-c", code, str(tmp)], check=True, cwd=ROOT,
                          capture_output=True, text=True,
                          env={**os.environ, "KERAS_BACKEND": "tensorflow"})
    digest = done.stdout.strip().splitlines()[-1]
    if digest != INIT_DIGEST:
        tmp.unlink(missing_ok=True)
        raise SystemExit(f"error: the initial weights drawn here ({digest[:12]}) are not the "
                         f"recorded ones ({INIT_DIGEST[:12]}); runs would not be comparable")
    os.replace(tmp, target)


def train_command(out: Path, path: str, seed: int, steps: int, data_dir: str | None) -> list:
    backend, precision, jit = parse_path(path)
    folder = run_folder(out, path, seed)
    command = [sys.executable, "-c", "from epi_orm_keras.commands.train import main; "
               "raise SystemExit(main())", "--backend", backend, "--precision", precision,
               "--jit-compile", jit, "--seed", str(seed), "--steps", str(steps),
               "--steps-per-epoch", str(max(steps // 4, 1)), "--holdout-scenes", "antinous",
               "--init-weights", str(out / "init.keras"), "--cache", str(out / "cache.h5"),
               "--run-dir", str(folder)]
    if data_dir:
        command += ["--data-dir", data_dir]
    if checkpoints_by_step(folder):
        return command + ["--resume"]
    # Stopped before its first checkpoint: nothing trained is lost by starting again.
    return command + (["--overwrite"] if (folder / "config.json").is_file() else [])


def keep_record(folder: Path, steps: int) -> None:
    """Copy a finished run's log.csv and config.json into :data:`RECORD`."""
    done = read_run(folder)
    if done is None or done["step"] < steps or folder.parent == RECORD:
        return
    (RECORD / folder.name).mkdir(parents=True, exist_ok=True)
    for name in ("log.csv", "config.json"):
        shutil.copyfile(folder / name, RECORD / folder.name / name)


def read_run(folder: Path) -> dict | None:
    """The last epoch of a run's log.csv (here, else in :data:`RECORD`), or None."""
    log = folder / "log.csv"
    if not log.is_file():
        log = RECORD / folder.name / "log.csv"
    if not log.is_file():
        return None
    rows = list(csv.DictReader(log.open()))
    if not rows:
        return None
    last = rows[-1]
    steps = int(float(last["step"]))
    return {"step": steps, "loss": float(last["loss"]), "held_out": float(last[HELD_OUT]),
            "pooled": float(last["val_badpix_0.07"])}


def report(out: Path, paths: list, seeds: list, steps: int) -> str:
    """The Markdown table of every path's finished runs and the rule's verdict."""
    runs = {path: [r for seed in seeds if (r := read_run(run_folder(out, path, seed)))
                   and r["step"] >= steps] for path in paths}
    ref = runs.get(REFERENCE, [])
    lines = ["| path | seeds done | last-epoch loss mean (min-max) | held-out BadPix 0.07 "
             "mean (min-max) | exact by the rule |",
             "| --- | --- | --- | --- | --- |"]
    for path, done in runs.items():
        if not done:
            lines.append(f"| {path} | 0 | - | - | - |")
            continue
        cells = []
        for key in ("loss", "held_out"):
            values = [r[key] for r in done]
            cells.append(f"{statistics.mean(values):.4f} ({min(values):.4f}-{max(values):.4f})")
        verdict = "reference" if path == REFERENCE else "-"
        if path != REFERENCE and len(ref) >= 2 and len(done) == len(seeds):
            inside = all(min(r[k] for r in ref) <= statistics.mean(x[k] for x in done)
                         <= max(r[k] for r in ref) for k in ("loss", "held_out"))
            verdict = "yes" if inside else "no"
        lines.append(f"| {path} | {len(done)} | {cells[0]} | {cells[1]} | {verdict} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/equal_learning"))
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--paths", nargs="+", default=[REFERENCE, "tensorflow:bf16",
                                                        "torch:bf16:on", "torch:fp32:on"])
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--report", action="store_true", help="print the table only")
    args = parser.parse_args(argv)
    try:
        for path in args.paths:
            parse_path(path)
    except ValueError as exc:
        parser.error(str(exc))
    if args.steps < 4:
        parser.error("--steps must be >= 4 (four epochs)")
    if not args.report:
        make_init(args.out / "init.keras")
        for seed in args.seeds:                 # seed-major: every path gets its seed 0 first
            for path in args.paths:
                done = read_run(run_folder(args.out, path, seed))
                if done and done["step"] >= args.steps:
                    continue
                print(f"equal learning: {path} seed {seed}", flush=True)
                code = subprocess.run(train_command(args.out, path, seed, args.steps,
                                                    args.data_dir), cwd=ROOT).returncode
                keep_record(run_folder(args.out, path, seed), args.steps)
                if code:
                    print(f"equal learning: {path} seed {seed} ended with {code}", flush=True)
                    if code == 130:
                        return code
    for seed in args.seeds:
        for path in args.paths:
            keep_record(run_folder(args.out, path, seed), args.steps)
    table = report(args.out, args.paths, args.seeds, args.steps)
    RECORD.mkdir(parents=True, exist_ok=True)
    (RECORD / "report.md").write_text(table + "\n")
    print(table)
    print(json.dumps({"out": str(args.out), "steps": args.steps, "seeds": args.seeds}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
