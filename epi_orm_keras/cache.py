"""Offline h5 patch cache: refocused cross-view stacks and labels per scene.

The original did EPIR offline in MATLAB and read PNGs while training; here one
h5 file holds what the sampler needs, built once:

    /attrs: fingerprint, settings (JSON), format version
    /train/<source>                attrs: kind (sources.SOURCE_KINDS), centre_rows
    /train/<source>/<level>/rows   uint8 (H, V, W + 2m, C)   (EPIStacks layout)
    /train/<source>/<level>/cols   uint8 (W, V, H + 2m, C)
    /train/<source>/<level>/label  float32 (H, W) = gt - alpha;  attrs: alpha
    /val/<source>/...              same, alpha = 0

Refocused views are rounded to uint8 grey levels, as the original's MATLAB
augmentation saved them as images. The fingerprint hashes every input file's
bytes and the settings; a cache whose fingerprint differs is stale. Every
dataset is stored with HDF5's Fletcher-32 checksum per chunk and the file with
checksummed metadata (``libver="latest"``), so damage anywhere in the file is
found when the cache is loaded, not trained on.

A build holds ``.<cache name>.lock`` beside the cache (:mod:`epi_orm_keras.locks`;
the small file stays, empty, when no build runs) and writes the finished file
through :func:`formats.atomic_path`; a build finds and removes the temporary
files of builds that were killed.

Build from the command line:
    python -m epi_orm_keras.cache build --out cache/hci.h5 [--refocus 8] [--synthetic 8]

(its flags are :class:`CacheSettings`' fields, the same as train.py's).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np

from . import epi, formats, lightfield, locks, refocus, runtime, synthetic
from .cli import error_exit
from .hci import CFG_FILE
from .progress import Progress
from .config import TRAINING_ORDER, CacheSettings
from .sources import (FORMAT_VERSION, CacheError, fingerprint, holdout_split, texture_images,
                      training_scenes, validation_scenes)

VAL_SYNTHETIC_SEED = 999_999
"""Seed of the held-out synthetic validation scene (never a training seed)."""


def _write_levels(group: h5py.Group, lf: lightfield.LightField, alphas, margin: int,
                  centre_rows=None, kind: str = "gt") -> None:
    """One h5 group per refocus level; ``centre_rows`` (lo, hi): the rows the
    sampler may centre patches on (default: all rows a patch fits around);
    ``kind``: the source's :data:`sources.SOURCE_KINDS` entry."""
    group.attrs["kind"] = kind
    if centre_rows is not None:
        group.attrs["centre_rows"] = np.asarray(centre_rows, np.int64)
    for k, alpha in enumerate(alphas):
        shifted = refocus.refocus_light_field(lf, float(alpha)) if alpha != 0 else lf
        rows = np.clip(np.rint(shifted.row_stack()), 0, 255).astype(np.uint8)
        cols = np.clip(np.rint(shifted.col_stack()), 0, 255).astype(np.uint8)
        stacks = epi.make_stacks(rows, cols, margin)
        level = group.create_group(f"{k:02d}")
        level.attrs["alpha"] = float(alpha)
        level.create_dataset("rows", data=stacks.rows, **CHECKSUMMED)
        level.create_dataset("cols", data=stacks.cols, **CHECKSUMMED)
        label = (np.full(shifted.shape, np.nan, np.float32) if shifted.gt_disp is None
                 else shifted.gt_disp.astype(np.float32))
        level.create_dataset("label", data=label, **CHECKSUMMED)


CHECKSUMMED = {"chunks": True, "fletcher32": True}
"""h5py dataset options: chunked storage with a Fletcher-32 checksum per chunk,
verified by HDF5 on every read."""


def _synthetic_config(settings: CacheSettings) -> synthetic.SyntheticConfig:
    height, width = settings.synthetic_size
    return synthetic.SyntheticConfig(height=height, width=width)


def build_cache(path, settings: CacheSettings, log=print, expected: str | None = None) -> Path:
    """Write the cache atomically: under a temporary name of its own, renamed
    into place only when complete and checked, while holding the cache's lock
    (:mod:`epi_orm_keras.locks`), so that two builders never share a file.

    Args:
        path: the cache file.
        settings: what goes in it.
        log: progress lines.
        expected: the settings' :func:`fingerprint` when the caller has it
            (each computation reads every source file).

    Raises:
        CacheError: no training source at all; ``path`` is a folder; the
            file cannot be written (full disk, read-only, no permission: the
            temporary file is removed and an existing cache is left as it was).
        LockError: another process is building this cache.
    """
    path = Path(path)
    if path.is_dir():
        raise CacheError(f"{path}: is a folder; the cache is a file path (e.g. {path / 'cache.h5'})")
    real = training_scenes(settings, warn=True)
    validation_scenes(settings)       # refuses a held-out or missing validation scene now
    if not real and settings.synthetic == 0:
        raise CacheError(f"no training data: no scene with GT under {settings.data_dir}/additional, "
                         "no --extra-scenes and --synthetic 0")
    kinds = {scene.name: kind for scene, kind in real.items()}
    unknown = sorted(set(settings.holdout_scenes) - set(kinds))
    if unknown:
        raise CacheError(f"holdout scenes {unknown} are not training scenes with GT under "
                         f"{settings.data_dir}/additional or --extra-scenes")
    partial = [name for name in settings.holdout_scenes if kinds[name] != "gt"]
    if partial:
        raise CacheError(f"holdout scenes {partial}: validation needs a GT at every pixel; "
                         "theirs is partial or absent")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CacheError(f"{path}: cannot create its folder ({exc.strerror or exc})") from None
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(locks.exclusive(path.with_name(f".{path.name}.lock"),
                                               f"cache {path}", log))
        except locks.LockError:
            raise
        except OSError as exc:
            raise CacheError(f"{path}: cannot write there ({formats.os_error_line(exc)})") from None
        _write_locked(path, settings, real, log, expected)
    return path


def _write_locked(path: Path, settings: CacheSettings, real: dict, log, expected) -> None:
    """:func:`build_cache` once the cache's lock is held."""
    try:
        for stale in formats.temp_files(path):     # the lock is ours: their writer is gone
            log(f"cache: removing {stale.name}, left by a build that was stopped")
            stale.unlink(missing_ok=True)
        # The free space is checked first: an HDF5 write that fails on a full
        # disk leaves h5py objects that fail again when they are finalised,
        # and the process then dies with a segmentation fault.
        need = expected_bytes(settings, real)
        free = shutil.disk_usage(path.parent).free
        if need > free:
            raise OSError(28, f"No space left for the cache: it needs about "
                              f"{need / 2**20:,.1f} MiB and {path.parent} has "
                              f"{free / 2**20:,.1f} MiB free (fewer --synthetic, --refocus or "
                              "a smaller --synthetic-size)", str(path))
        try:
            runtime.check_memory(need, f"the cache {path} (loaded whole for training)",
                                 "fewer --synthetic or --refocus levels, or a smaller "
                                 "--synthetic-size")
        except runtime.RuntimeSettingError as exc:
            raise CacheError(str(exc)) from None
        count = len(real) + settings.synthetic + len(settings.val_scenes)
        log(f"cache: building {path}: {count} scenes x up to {max(settings.refocus, 1)} "
            f"refocus levels, about {need / 2**20:,.0f} MiB ({free / 2**20:,.0f} MiB free)")
        with formats.atomic_path(path) as tmp:
            _write_cache(tmp, settings, real, log, expected or fingerprint(settings))
            _check_written(tmp)
    except OSError as exc:
        raise CacheError(f"{path}: cannot write the cache ({formats.os_error_line(exc)}); "
                         "nothing was replaced") from None


def _check_written(path: Path) -> None:
    """A finished cache file opens and holds a training scene with all three arrays.

    Raises:
        CacheError: it does not.
    """
    with h5py.File(path, "r") as f:
        scenes = list(f["train"].values())
        if not scenes or any({"rows", "cols", "label"} - set(level) for scene in scenes
                             for level in scene.values()):
            raise CacheError(f"{path}: incomplete after writing")


def expected_bytes(settings: CacheSettings, real: dict) -> int:
    """About how many bytes the cache of ``settings`` takes: per level two
    uint8 EPI stacks (padded by the patch margin) and a float32 label map."""
    margin = settings.margin
    levels = max(settings.refocus, 1)

    def level(height, width):
        return 2 * 9 * (height + 2 * margin) * (width + 2 * margin) * 3 + 4 * height * width

    def size_of(folder):
        params = (formats.read_parameters(folder / CFG_FILE)
                  if (folder / CFG_FILE).is_file() else formats.SceneParameters())
        return (params.image_resolution_y_px or 512, params.image_resolution_x_px or 512)

    synthetic_size = tuple(settings.synthetic_size)
    total = sum(levels * level(*size_of(Path(scene))) for scene in real)
    total += settings.synthetic * levels * level(*synthetic_size)
    total += sum(level(*synthetic_size) for name in settings.val_scenes if name == "synthetic")
    total += sum(level(512, 512) for name in settings.val_scenes if name != "synthetic")
    total += sum(level(*size_of(Path(scene))) for scene in real
                 if Path(scene).name in settings.holdout_scenes)
    return int(total * 1.02) + 2**20                 # HDF5's chunk index and attributes


def _write_cache(target, settings: CacheSettings, real: dict, log, digest: str) -> None:
    """Every group of the cache into the file ``target``, a scene at a time
    (memory holds one scene's levels); ``real``: the training scene folders
    and their kinds (:func:`sources.training_scenes`)."""
    textures = texture_images(settings)
    margin = settings.margin
    bar = Progress(len(real) + settings.synthetic + len(settings.val_scenes), "cache: scene",
                   log)
    done = 0
    with h5py.File(target, "w", libver="latest") as f:
        f.attrs["fingerprint"] = digest
        f.attrs["settings"] = settings.to_json()
        f.attrs["format_version"] = FORMAT_VERSION
        train = f.create_group("train")
        val = f.create_group("val")
        for scene, kind in real.items():
            lf = lightfield.read_light_field(scene)
            alphas = refocus.refocus_schedule(*lf.disparity_range(), settings.refocus)
            labelled = (f", GT on {100 * np.isfinite(lf.gt_disp).mean():.1f}% of the pixels"
                        if kind == "partial" else ", no GT" if kind == "none" else "")
            rows = None
            if scene.name in settings.holdout_scenes:
                rows, held = holdout_split(lf.shape[0], settings.holdout_rows, margin, scene)
                _write_levels(val.create_group(f"{scene.name}_holdout"), lf, [0.0], margin, held)
            _write_levels(train.create_group(scene.name), lf, alphas, margin, rows, kind)
            done += 1
            bar.update(done, f"{scene.name} ({len(alphas)} levels{labelled})")
        for i in range(settings.synthetic):
            lf = synthetic.generate_light_field(settings.synthetic_seed + i,
                                                _synthetic_config(settings), textures or None)
            alphas = refocus.refocus_schedule(*lf.disparity_range(), settings.refocus)
            _write_levels(train.create_group(lf.name), lf, alphas, margin)
            done += 1
            bar.update(done, f"{lf.name} ({len(alphas)} levels)")
        for name in settings.val_scenes:
            if name == "synthetic":
                lf = synthetic.generate_light_field(VAL_SYNTHETIC_SEED, _synthetic_config(settings),
                                                    textures or None, name="synthetic_val")
            else:
                lf = lightfield.load_scene(name, settings.data_dir)
            _write_levels(val.create_group(lf.name), lf, [0.0], margin)
            done += 1
            bar.update(done, f"{lf.name} (validation)")


@dataclasses.dataclass
class CachedSource:
    """One (scene, refocus level) in memory.

    Attributes:
        name: the scene's name.
        alpha: the level's refocus shift (px); ``label`` is ``gt - alpha``.
        stacks: the level's :class:`epi.EPIStacks`.
        label: float32 (H, W); NaN where the scene has no label.
        kind: the scene's :data:`sources.SOURCE_KINDS` entry ("gt",
            "partial", "none"), decided when the cache was built.
        centre_rows: (lo, hi), the rows patches may be centred on (a scene
            with a held-out region), or None for every row a patch fits around.
        centres: for a "partial" scene, the flat indices (y * W + x) of the
            labelled pixels a patch may be centred on; else None.
    """

    name: str
    alpha: float
    stacks: epi.EPIStacks
    label: np.ndarray
    kind: str = "gt"
    centre_rows: tuple | None = None
    centres: np.ndarray | None = None


@dataclasses.dataclass
class Cache:
    """A patch cache in memory (:func:`load_cache`).

    Attributes:
        train: per training scene, the list of its :class:`CachedSource` levels.
        val: per validation scene, its one level.
        attrs: the file's attributes (fingerprint, settings, format_version).
    """

    train: list
    val: list
    attrs: dict

    @property
    def train_names(self) -> list:
        return [levels[0].name for levels in self.train]

    def kinds(self) -> dict:
        """``{training scene name: kind}``."""
        return {levels[0].name: levels[0].kind for levels in self.train}


def labelled_centres(label: np.ndarray, margin: int, centre_rows=None) -> np.ndarray:
    """Flat indices of the pixels the sampler may centre a patch on: inside
    ``margin`` of every edge, within ``centre_rows``, and labelled (finite).

    Returns:
        int64 (n,) sorted.

    Raises:
        CacheError: no usable centre.
    """
    finite = np.isfinite(label)
    height, width = label.shape
    low, high = centre_rows or (margin, height - margin)
    allowed = np.zeros_like(finite)
    allowed[max(low, margin):min(high, height - margin), margin:width - margin] = True
    centres = np.flatnonzero(finite & allowed)
    if centres.size == 0:
        raise CacheError(f"a partially labelled source has no labelled pixel a patch fits "
                         f"around (margin {margin}, centre rows {centre_rows})")
    return centres


def load_cache(path, expected_fingerprint: str | None = None,
               input_y_order: str = TRAINING_ORDER) -> Cache:
    """Read the whole cache into memory.

    Args:
        path: the cache file.
        expected_fingerprint: refuse a cache whose fingerprint differs (stale).
        input_y_order: the view order of the model that reads the patches
            (:attr:`ModelConfig.input_y_order`); the stacks cut ``input_y`` so.

    Returns:
        :class:`Cache`.

    Raises:
        CacheError: missing, truncated, corrupt, or stale (fingerprint differs).
    """
    path = Path(path)
    if not path.is_file():
        raise CacheError(f"{path}: cache file not found")
    try:
        with h5py.File(path, "r") as f:
            attrs = {key: (v.decode() if isinstance(v, bytes) else v) for key, v in f.attrs.items()}
            if "fingerprint" not in attrs or "train" not in f:
                raise CacheError(f"{path}: not an EPI-ORM patch cache (no fingerprint / train group)")
            if attrs.get("format_version") != FORMAT_VERSION:
                raise CacheError(f"{path}: written by another version of this project (format "
                                 f"{attrs.get('format_version')}, this one reads "
                                 f"{FORMAT_VERSION}); delete it to rebuild")
            if expected_fingerprint is not None and attrs["fingerprint"] != expected_fingerprint:
                raise CacheError(f"{path}: stale cache: fingerprint {attrs['fingerprint'][:12]} "
                                 f"does not match the current data and settings "
                                 f"({expected_fingerprint[:12]}); rebuild it")
            margin = CacheSettings.from_dict(json.loads(attrs["settings"])).margin
            groups = []
            for split in ("train", "val"):
                scenes = []
                for scene_name, scene in f[split].items():
                    rows = scene.attrs.get("centre_rows")
                    rows = None if rows is None else tuple(int(r) for r in rows)
                    kind = str(scene.attrs["kind"])
                    levels = [CachedSource(scene_name, float(level.attrs["alpha"]),
                                           epi.EPIStacks(_verified(level, "rows"),
                                                         _verified(level, "cols"), margin,
                                                         input_y_order),
                                           _verified(level, "label"), kind, rows)
                              for _, level in sorted(scene.items())]
                    _refuse_degenerate(path, split, scene_name, levels)
                    if kind == "partial":     # every level's label is gt - alpha: same pixels
                        centres = labelled_centres(levels[0].label, margin, rows)
                        levels = [dataclasses.replace(level, centres=centres) for level in levels]
                    scenes.append(levels)
                groups.append(scenes)
    except CacheError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise CacheError(f"{path}: truncated or corrupt cache file ({exc}); delete it to rebuild") from None
    if not groups[0]:
        raise CacheError(f"{path}: cache holds no training scene")
    return Cache(groups[0], [levels[0] for levels in groups[1]], attrs)


def _refuse_degenerate(path: Path, split: str, scene: str, levels: list) -> None:
    """Refuse arrays that no build writes, whatever their checksums say (all
    zeros checksum to zero): constant views, or no finite label in a scene
    whose kind says it has labels.

    Raises:
        CacheError: naming the file, the scene and what is wrong.
    """
    for level in levels:
        for name in ("rows", "cols"):
            array = getattr(level.stacks, name)
            if array.size and array.min() == array.max():
                raise CacheError(f"{path}: {split}/{scene}: every value of {name} is "
                                 f"{array.flat[0]} (a damaged or unfinished build); delete it "
                                 "to rebuild")
        finite = np.isfinite(level.label)
        if not finite.any() and level.kind != "none":
            raise CacheError(f"{path}: {split}/{scene}: no finite label in a scene with GT; "
                             "delete it to rebuild")


def _verified(group: h5py.Group, name: str) -> np.ndarray:
    """Read a dataset whose chunks HDF5 checks against their Fletcher-32 sums.

    Raises:
        CacheError: the dataset has no checksum, or a chunk fails its check.
    """
    dataset = group[name]
    if not dataset.fletcher32:
        raise CacheError(f"{group.file.filename}: {dataset.name} carries no checksum (written "
                         "by an older version); delete the cache to rebuild it")
    try:
        return dataset[...]
    except OSError as exc:
        raise CacheError(f"{group.file.filename}: {dataset.name} fails its checksum, the file is "
                         f"damaged ({exc}); delete it to rebuild") from None


def ensure_cache(path, settings: CacheSettings, log=print, expected: str | None = None) -> Path:
    """Build the cache if missing; rebuild it if its fingerprint is stale
    (``expected``: the settings' fingerprint, when the caller has it)."""
    path = Path(path)
    expected = expected or fingerprint(settings)
    if path.is_file():
        if _read_fingerprint(path) == expected:
            return path
        log(f"cache: {path} is stale (settings or data changed): rebuilding")
    return build_cache(path, settings, log=log, expected=expected)


def _read_fingerprint(path: Path) -> str:
    try:
        with h5py.File(path, "r") as f:
            value = f.attrs.get("fingerprint")
    except OSError as exc:
        raise CacheError(f"{path}: truncated or corrupt cache file ({exc}); delete it to rebuild") from None
    if value is None:
        raise CacheError(f"{path}: not an EPI-ORM patch cache (no fingerprint)")
    return value.decode() if isinstance(value, bytes) else str(value)


def main(argv=None) -> int:
    from . import cli

    runtime.plain_warnings()
    parser = argparse.ArgumentParser(prog="python -m epi_orm_keras.cache",
                                     description="Build the offline patch cache.")
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="build (or rebuild) a cache file")
    build.add_argument("--out", type=Path, default=Path("cache/hci.h5"),
                       help="cache file to write (default: cache/hci.h5)")
    cli.add_config_arguments(build, CacheSettings, "cache settings")
    args = parser.parse_args(argv)
    cli.check_config_arguments(build, args, CacheSettings)
    given = cli.given_values(args, CacheSettings)
    try:
        data_dir = lightfield.resolve_data_dir(given.pop("data_dir", None))
        settings = CacheSettings(data_dir=str(data_dir) if data_dir else None, **given)
        build_cache(args.out, settings)
    except (CacheError, formats.LightFieldError, locks.LockError) as exc:
        return error_exit(exc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
