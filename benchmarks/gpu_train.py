"""Time-bounded EPI-ORM training on a GPU machine with the JAX backend.

The GPU machine this is meant for has JAX (with CUDA) but neither TensorFlow
nor Keras nor a network. So the work is split in two:

    # here: a machine with the dataset and pip (writes a git-ignored folder)
    python -m benchmarks.gpu_train pack --bundle gpu_bundle
    # there: from the repository root, the bundle beside the code
    python3 -m benchmarks.gpu_train run --bundle gpu_bundle --out $OUT --minutes 9

``pack`` copies what the cache needs (the training scenes with GT: their 17
cross views, GT and parameters.cfg; the centre views of the texture scenes;
never a test scene) and downloads the wheels of Keras and of the two
packages Keras needs that such a machine lacks (namex, optree; for the target
Python, default 3.12). ``run`` installs those wheels into a private folder if
Keras is not importable, re-starts itself with the JAX backend, builds the
patch cache in a scratch folder, times a few training steps to size the run
(``steps/s x`` the time left, minus a reserve for validation), and trains with
:func:`epi_orm_keras.training.train`: the committed weights as the start,
the antinous held-out region as the real validation (best.keras picked by
it), bf16, the warm-up + cosine learning-rate schedule. A callback stops the
run at the deadline in any case (the epoch-end checkpoint and validation
still run). Into ``--out`` go, flat: best.keras, log.csv, config.json,
progress.png, summary.json (device, steps, steps/s, timings, best scores)
and train.log.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WHEELS = ("keras", "namex", "optree")
"""Distributions Keras 3 needs that a JAX-only GPU machine lacks (its other
requirements, numpy, h5py, absl-py, rich, ml-dtypes, packaging, are there)."""
SITE = Path("/tmp/epi_orm_site")
"""Where ``run`` installs the bundle's wheels when Keras is not importable."""


GPU_DEFAULTS = {"backend": "jax", "precision": "bf16", "lr_schedule": "cosine", "lr_warmup": 500,
                "seed": 17, "epochs": 8, "monitor": "val_antinous_holdout_badpix_0.07"}
"""Where ``run`` differs from train.py's defaults: JAX, bf16, the warm-up +
cosine schedule, 8 validations, best.keras by antinous' held-out rows; and
the bundled weights as the start (``presets.BUNDLED_PRESET``; ``--init-weights
none``: from scratch)."""
GPU_DATA_DEFAULTS = {"synthetic": 8, "holdout_scenes": ("antinous",), "val_scenes": ("synthetic",)}
"""The same for the training data (:class:`~epi_orm_keras.config.CacheSettings`)."""


def run_config(args, scratch: Path):
    """The run's TrainConfig: train.py's defaults, then :data:`GPU_DEFAULTS`,
    then the flags given; the data from the bundle, the run and cache in
    ``scratch``. Its steps are sized later unless ``--steps`` is given."""
    from epi_orm_keras import cli
    from epi_orm_keras.config import CacheSettings, ModelConfig, TrainConfig
    from epi_orm_keras.presets import BUNDLED_PRESET

    given = {**GPU_DEFAULTS, "init_weights": BUNDLED_PRESET,
             **cli.given_values(args, TrainConfig)}       # init_weights None for 'none'
    data = CacheSettings(**{**GPU_DATA_DEFAULTS, **cli.given_values(args, CacheSettings),
                            "data_dir": str(args.bundle / "hci")})
    return TrainConfig(**{**given, "run_dir": str(scratch / "run"),
                          "cache": str(scratch / "cache.h5")},
                       data=data, model=ModelConfig(**cli.given_values(args, ModelConfig)))


def copy_scenes(data_dir: Path, bundle: Path) -> list:
    """Copy into ``bundle/hci/additional`` what the cache reads: each training
    scene with GT (17 cross views, GT, parameters.cfg) and the centre view (and
    cfg) of each texture scene of :class:`CacheSettings`; other scenes are
    skipped, a test scene under ``additional/`` is refused.

    Returns:
        the copied source paths.
    """
    from epi_orm_keras import hci, lightfield
    from epi_orm_keras.cache import CacheSettings

    textures = CacheSettings().texture_scenes
    scenes_out = bundle / "hci" / "additional"
    if scenes_out.exists():
        shutil.rmtree(scenes_out)
    copied = []
    for scene in sorted((data_dir / "additional").iterdir()):
        try:
            hci.check_source_scene(scene.name, "training scene", scene)
        except hci.HeldOutSceneError as exc:
            raise SystemExit(f"error: {exc}") from None
        if (scene / hci.GT_FILE).is_file():
            files = [scene / hci.GT_FILE] + [scene / lightfield.view_file_name(r, c)
                                              for r, c in dict.fromkeys(lightfield.cross_views())]
        elif scene.name in textures:
            files = [scene / lightfield.view_file_name(hci.CENTRE_VIEW, hci.CENTRE_VIEW)]
        else:
            continue
        files += [scene / hci.CFG_FILE] if (scene / hci.CFG_FILE).is_file() else []
        (scenes_out / scene.name).mkdir(parents=True)
        for file in files:
            shutil.copy2(file, scenes_out / scene.name / file.name)
            copied.append(file)
    return copied


def _pack(args) -> int:
    from epi_orm_keras import data_folder

    bundle = args.bundle
    copied = copy_scenes(Path(data_folder.resolve_data_dir(args.data_dir)), bundle)
    scenes_out = bundle / "hci" / "additional"
    wheels = bundle / "wheels"
    if wheels.exists():
        shutil.rmtree(wheels)
    from importlib import metadata

    pins = [f"{name}=={metadata.version(name)}" for name in WHEELS]
    platforms = [f"--platform=manylinux_2_{n}_x86_64" for n in (17, 27, 28)] + [
        "--platform=manylinux2014_x86_64"]
    subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
                    "--only-binary=:all:", f"--python-version={args.python_version}",
                    "--implementation=cp", *platforms, "-d", str(wheels), *pins], check=True)
    size = sum(p.stat().st_size for p in bundle.rglob("*") if p.is_file())
    (bundle / "MANIFEST.json").write_text(json.dumps({
        "scenes": sorted(p.name for p in scenes_out.iterdir()), "files": len(copied),
        "wheels": sorted(p.name for p in wheels.iterdir()), "bytes": size}, indent=2))
    print(f"{bundle}: {len(copied)} scene files, {len(pins)} wheels ({', '.join(pins)}), "
          f"{size / 2**20:.1f} MiB")
    return 0


def _ensure_keras(args) -> None:
    """Re-exec with the bundle's wheels on the path when Keras is missing, and
    with KERAS_BACKEND set, so both hold before Keras is first imported."""
    env = dict(os.environ)
    restart = env.get("KERAS_BACKEND") != args.backend
    env["KERAS_BACKEND"] = args.backend
    try:
        import keras  # noqa: F401
    except ImportError:
        wheels = sorted((args.bundle / "wheels").glob("*.whl"))
        if not wheels or env.get("EPI_ORM_SITE_INSTALLED"):
            raise SystemExit(f"error: Keras is not installed and {args.bundle / 'wheels'} holds "
                             "no usable wheels; run `python -m benchmarks.gpu_train pack` on a machine with pip")
        installed = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-index",
                                    "--no-deps", "--no-compile", "--upgrade", "--target", str(SITE),
                                    *map(str, wheels)])
        if installed.returncode:
            raise SystemExit(f"error: pip could not install {args.bundle / 'wheels'} for this Python "
                             f"{sys.version_info.major}.{sys.version_info.minor} (see above); pack "
                             "again with --python-version set to it")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(SITE), str(ROOT),
                                                          env.get("PYTHONPATH")]))
        env["EPI_ORM_SITE_INSTALLED"] = "1"
        restart = True
    if restart:
        sys.stdout.flush()
        os.execve(sys.executable, [sys.executable, "-m", "benchmarks.gpu_train", *sys.argv[1:]],
                  env)


def _run(args) -> int:
    started = time.monotonic()
    deadline = started + args.minutes * 60
    _ensure_keras(args)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import keras
    import numpy as np

    from epi_orm_keras import cache as cache_lib
    from epi_orm_keras import plan
    from epi_orm_keras.model import build_model
    from epi_orm_keras.sampling import TRAIN_STREAM, PatchDataset
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.optimizer import compile_model
    from epi_orm_keras.training import train

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    scratch = args.scratch
    scratch.mkdir(parents=True, exist_ok=True)
    log_file = open(out / "train.log", "a")

    def log(*parts):
        line = " ".join(str(p) for p in parts)
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    import jax

    devices = [f"{d.platform}:{d.device_kind}" for d in jax.devices()]
    log(f"backend {keras.backend.backend()}, keras {keras.__version__}, jax {jax.__version__}, "
        f"devices {devices}")
    cfg = run_config(args, scratch)
    data, model_cfg = cfg.data, cfg.model
    cache_path = Path(cfg.cache)
    t0 = time.monotonic()
    cache_lib.ensure_cache(cache_path, data, log=log)
    cache_s = time.monotonic() - t0
    log(f"cache ready in {cache_s:.0f} s")

    # Size the run: time training steps of the same network on real batches.
    loaded = cache_lib.load_cache(cache_path, model_cfg.input_y_order, cache_lib.fingerprint(data))
    train_sources = loaded.train
    probe = build_model(model_cfg, dtype=plan.dtype_policy_name(cfg.precision))
    compile_model(probe, cfg.lr)
    batches = PatchDataset(train_sources, cfg.batch_size, args.probe_steps + 3, cfg.seed + 1, 0,
                           TRAIN_STREAM)
    t0 = time.monotonic()
    probe.train_on_batch(*batches[0])
    compile_s = time.monotonic() - t0
    for k in (1, 2):
        probe.train_on_batch(*batches[k])
    t0 = time.monotonic()
    for k in range(3, args.probe_steps + 3):
        loss = probe.train_on_batch(*batches[k])
    float(np.asarray(loss))
    probe_rate = args.probe_steps / (time.monotonic() - t0)
    del probe
    keras.backend.clear_session()
    left = deadline - time.monotonic()
    steps = cfg.total_steps or max(2 * cfg.epochs, int(probe_rate * left * (1 - args.reserve)))
    steps_per_epoch = max(1, steps // cfg.epochs)
    steps = steps_per_epoch * cfg.epochs
    log(f"first step (compile) {compile_s:.1f} s, {probe_rate:.2f} steps/s; {left:.0f} s left: "
        f"{steps} steps = {cfg.epochs} x {steps_per_epoch}")
    cfg = dataclasses.replace(cfg, total_steps=steps, steps_per_epoch=steps_per_epoch,
                              checkpoint_every=steps_per_epoch,
                              lr_warmup=min(cfg.lr_warmup, steps // 4))

    class Deadline(keras.callbacks.Callback):
        """Stops at the deadline; fit still ends the epoch (checkpoint, validation)."""

        def on_train_batch_end(self, batch, logs=None):
            if time.monotonic() > deadline - args.finish_s:
                self.model.stop_training = True

    t0 = time.monotonic()
    run_dir = Path(cfg.run_dir)
    result = train(cfg, overwrite=True, log=log, callbacks=[Deadline()], verbose=2)
    train_s = time.monotonic() - t0
    rows = read_log(run_dir / "log.csv")
    for name in ("best.keras", "log.csv", "config.json", "progress.png"):
        if (run_dir / name).is_file():
            shutil.copy2(run_dir / name, out / name)
    best = min(rows, key=lambda r: float(r[cfg.monitor])) if rows else {}
    summary = {
        "devices": devices, "backend": keras.backend.backend(), "precision": cfg.precision,
        "keras": keras.__version__, "jax": jax.__version__, "filters": cfg.model.filters,
        "batch_size": cfg.batch_size, "cache_seconds": round(cache_s, 1),
        "first_step_seconds": round(compile_s, 1), "probe_steps_per_s": round(probe_rate, 2),
        "planned_steps": steps, "steps_done": result["step"],
        "train_seconds": round(train_s, 1),
        "fit_steps_per_s": round(result["step"] / float(rows[-1]["seconds"]), 2) if rows else None,
        "best_epoch": best.get("epoch"), "best": {k: float(v) for k, v in best.items()
                                                  if k.startswith("val_")},
        "total_seconds": round(time.monotonic() - started, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log(json.dumps(summary, indent=2))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    pack = sub.add_parser("pack", help="copy the scenes and download the wheels into a bundle")
    pack.add_argument("--bundle", type=Path, default=ROOT / "gpu_bundle")
    pack.add_argument("--data-dir", default=None, help="HCI root ($EPI_ORM_DATA when not given)")
    pack.add_argument("--python-version", default="3.12", help="the GPU machine's Python")
    run = sub.add_parser("run", help="install from the bundle if needed, build the cache, train")
    run.add_argument("--bundle", type=Path, default=ROOT / "gpu_bundle")
    run.add_argument("--out", type=Path, required=True, help="output folder (flat)")
    run.add_argument("--scratch", type=Path, default=Path("/tmp/epi_orm_gpu"),
                     help="cache and run folder (large; not copied to --out)")
    run.add_argument("--minutes", type=float, default=9.0, help="wall-clock bound of the whole run")
    run.add_argument("--finish-s", type=float, default=45.0,
                     help="seconds before the bound at which training stops (final validation, "
                          "checkpoint and copies take the rest)")
    run.add_argument("--reserve", type=float, default=0.25,
                     help="share of the time left kept for validation, BN recomputation and checkpoints")
    run.add_argument("--probe-steps", type=int, default=20,
                     help="training steps timed to size the run")
    from epi_orm_keras import cli
    from epi_orm_keras.config import CacheSettings, ModelConfig, TrainConfig

    cli.add_config_arguments(run, TrainConfig, "training (train.py's flags; defaults as "
                                               "GPU_DEFAULTS says where they differ)")
    cli.add_config_arguments(run, CacheSettings, "training data")
    cli.add_config_arguments(run, ModelConfig, "model")
    args = parser.parse_args(argv)
    if args.command == "pack":
        return _pack(args)
    for cls in (TrainConfig, CacheSettings, ModelConfig):
        cli.check_config_arguments(run, args, cls)
    if getattr(args, "init_weights", None) == "none":
        args.init_weights = None
    args.backend = getattr(args, "backend", None) or GPU_DEFAULTS["backend"]
    return _run(args)


if __name__ == "__main__":
    raise SystemExit(main())
