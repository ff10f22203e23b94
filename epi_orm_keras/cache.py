"""Offline h5 patch cache (the original refocused in MATLAB and saved images):

    /attrs: fingerprint, settings (JSON), format_version
    /train/<scene>                attrs: kind (sources.SourceKind), centre_rows, labels
                                  (their provenance: GT or a teacher's map, teacher.py)
    /train/<scene>/<level>/rows   uint8 (H, V, W + 2m, C)   (epi.gather_layout)
    /train/<scene>/<level>/cols   uint8 (W, V, H + 2m, C)
    /train/<scene>/<level>/label  float32 (H, W) = gt - alpha;  attrs: alpha
    /val/<scene>/...              the same, one level, alpha = 0

Views are rounded to uint8 as the original's images were. A changed input
makes the cache stale (:func:`sources.fingerprint`); Fletcher-32 checksums
find damage at load time. Built by training, or by ``epi-orm-cache build``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np

from . import (data_folder, epi, errors, formats, lightfield, locks, memory, refocus, synthetic,
               teacher)
from .hci import GT_FILE
from .config import CacheSettings
from .errors import one_line
from .hci import TRAINING_SCENES
from .progress import Progress
from .sources import (FORMAT_VERSION, CacheError, SourceKind, expected_bytes, fingerprint, holdout_name,
                      holdout_split, texture_images, training_scenes, validation_scenes)

VAL_SYNTHETIC_SEED = 999_999
"""Seed of the held-out synthetic validation scene (never a training seed)."""

CHECKSUMMED = {"chunks": True, "fletcher32": True}
"""h5py options of every dataset: chunks checked by HDF5 on every read."""


def _write_levels(group: h5py.Group, lf: lightfield.LightField, alphas, margin: int,
                  centre_rows=None, kind: SourceKind = SourceKind.GT) -> None:
    """One h5 group per refocus level of ``lf`` under ``group``."""
    group.attrs["kind"] = kind.value
    if centre_rows is not None:
        group.attrs["centre_rows"] = np.asarray(centre_rows, np.int64)
    for k, alpha in enumerate(alphas):
        shifted = refocus.refocus_light_field(lf, float(alpha)) if alpha != 0 else lf
        rows, cols = epi.gather_layout(
            *(np.clip(np.rint(views), 0, 255).astype(np.uint8)
              for views in (shifted.row_stack(), shifted.col_stack())), margin)
        level = group.create_group(f"{k:02d}")
        level.attrs["alpha"] = float(alpha)
        level.create_dataset("rows", data=rows, **CHECKSUMMED)
        level.create_dataset("cols", data=cols, **CHECKSUMMED)
        label = (np.full(shifted.shape, np.nan, np.float32) if shifted.gt_disp is None
                 else shifted.gt_disp.astype(np.float32))
        level.create_dataset("label", data=label, **CHECKSUMMED)


def _synthetic_config(settings: CacheSettings) -> synthetic.SyntheticConfig:
    height, width = settings.synthetic_size
    return synthetic.SyntheticConfig(height=height, width=width)


def build_cache(path, settings: CacheSettings, log=print, expected: str | None = None,
                scenes: dict | None = None) -> Path:
    """Write the cache atomically, holding ``.<name>.lock`` beside it.

    Args:
        path: the cache file.
        settings: what goes in it.
        log: progress lines.
        expected: the settings' :func:`sources.fingerprint`, when the caller has it.
        scenes: :func:`sources.training_scenes` of ``settings``, when the
            caller has it (each call reads every training scene's GT).

    Raises:
        CacheError: no training source; a bad holdout scene; ``path`` is a
            folder or cannot be written (an existing cache is left as it was).
        LockError: another process is building this cache.
    """
    path = Path(path)
    if path.is_dir():
        raise CacheError(f"{path}: is a folder; the cache is a file path (e.g. {path / 'cache.h5'})")
    real = training_scenes(settings) if scenes is None else scenes
    missing = [name for name in TRAINING_SCENES if name not in {p.name for p in real}]
    if missing and settings.data_dir:
        warnings.warn(f"training scenes without GT or not found under {settings.data_dir}/"
                      f"additional: {len(missing)} of the paper's {len(TRAINING_SCENES)} "
                      f"(labelled: {_labelled(settings, real) or 'none'})", stacklevel=2)
    validation_scenes(settings)       # refuses a held-out or missing validation scene now
    if not real and settings.synthetic == 0:
        raise CacheError(f"no training data: no scene with GT under {settings.data_dir}/additional, "
                         "no --extra-scenes and --synthetic 0")
    kinds = {scene.name: kind for scene, kind in real.items()}
    unknown = sorted(set(settings.holdout_scenes) - set(kinds))
    if unknown:
        raise CacheError(f"holdout scenes {unknown} are not training scenes with GT under "
                         f"{settings.data_dir}/additional or --extra-scenes")
    unlabelled = [name for name in settings.holdout_scenes if kinds[name] is SourceKind.NONE]
    if unlabelled:
        raise CacheError(f"holdout scenes {unlabelled}: validation needs labels; these scenes "
                         "have none")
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
            raise CacheError(f"{path}: cannot write there ({one_line(exc)})") from None
        _write_locked(path, settings, real, log, expected or fingerprint(settings, real))
    return path


def _labelled(settings: CacheSettings, real: dict) -> str:
    """The labelled training scenes, each with where its labels come from."""
    teachers = teacher.teacher_maps(settings)
    return ", ".join(f"{p.name} ({'teacher labels' if Path(p) in teachers else 'GT'})"
                     for p, kind in real.items() if kind is not SourceKind.NONE)


def _write_locked(path: Path, settings: CacheSettings, real: dict, log, digest: str) -> None:
    """:func:`build_cache` once the cache's lock is held."""
    try:
        for stale in formats.temp_files(path):     # the lock is ours: their writer is gone
            log(f"cache: removing {stale.name}, left by a build that was stopped")
            stale.unlink(missing_ok=True)
        # An HDF5 write that fails on a full disk leaves h5py objects that
        # segfault when finalised: the space is checked before writing.
        need = expected_bytes(settings, real)
        free = shutil.disk_usage(path.parent).free
        if need > free:
            raise OSError(28, f"No space left for the cache: it needs about "
                              f"{need / 2**20:,.1f} MiB and {path.parent} has "
                              f"{free / 2**20:,.1f} MiB free (fewer --synthetic, --refocus or "
                              "a smaller --synthetic-size)", str(path))
        try:
            memory.check_memory(need, f"the cache {path} (loaded whole for training)",
                                 "fewer --synthetic or --refocus levels, or a smaller "
                                 "--synthetic-size")
        except errors.RuntimeSettingError as exc:
            raise CacheError(str(exc)) from None
        count = len(real) + settings.synthetic + len(settings.val_scenes)
        log(f"cache: building {path}: {count} scenes x up to {max(settings.refocus, 1)} "
            f"refocus levels, about {need / 2**20:,.0f} MiB ({free / 2**20:,.0f} MiB free)")
        with formats.atomic_path(path) as tmp:
            _write_cache(tmp, settings, real, log, digest)
            _check_written(tmp)
    except OSError as exc:
        line = one_line(exc)
        raise CacheError(line if line.startswith(f"{path}: ") else
                         f"{path}: cannot write the cache ({line}); nothing was replaced") from None


def _check_written(path: Path) -> None:
    """Raise CacheError unless the written file holds a training scene with all three arrays."""
    with h5py.File(path, "r") as f:
        scenes = list(f["train"].values())
        if not scenes or any({"rows", "cols", "label"} - set(level) for scene in scenes
                             for level in scene.values()):
            raise CacheError(f"{path}: incomplete after writing")


def _write_cache(target, settings: CacheSettings, real: dict, log, digest: str) -> None:
    """Every group of the cache into ``target``, one scene in memory at a time."""
    textures = texture_images(settings)
    margin = settings.margin
    bar = Progress(len(real) + settings.synthetic + len(settings.val_scenes), "cache: scene",
                   log)
    done = 0
    with formats.guarded_h5(target, libver="latest") as (f, guard):
        f.attrs["fingerprint"] = digest
        f.attrs["settings"] = settings.to_json()
        f.attrs["format_version"] = FORMAT_VERSION
        train = f.create_group("train")
        val = f.create_group("val")
        teachers = teacher.teacher_maps(settings)
        for scene, kind in real.items():
            lf = lightfield.read_light_field(scene)
            labels = teachers.get(Path(scene))
            if labels is not None:
                lf = dataclasses.replace(lf, gt_disp=teacher.teacher_label(labels))
            alphas = refocus.refocus_schedule(*lf.disparity_range(), settings.refocus)
            what = labels.provenance if labels is not None else "GT"
            labelled = (f", {what} on {100 * np.isfinite(lf.gt_disp).mean():.1f}% of the pixels"
                        if kind is SourceKind.PARTIAL else ", no GT" if kind is SourceKind.NONE
                        else "")
            rows = None
            provenance = labels.provenance if labels is not None else f"ground truth ({GT_FILE})"
            if scene.name in settings.holdout_scenes:
                rows, held = holdout_split(lf.shape[0], settings.holdout_rows, margin, scene)
                group = val.create_group(holdout_name(scene.name))
                _write_levels(group, lf, [0.0], margin, held, kind)
                group.attrs["labels"] = provenance
            group = train.create_group(scene.name)
            _write_levels(group, lf, alphas, margin, rows, kind)
            group.attrs["labels"] = provenance
            done += 1
            bar.update(done, f"{scene.name} ({len(alphas)} levels{labelled})")
            guard.raise_error()            # a full disk stops the build here
        for i in range(settings.synthetic):
            lf = synthetic.generate_light_field(settings.synthetic_seed + i,
                                                _synthetic_config(settings), textures or None)
            alphas = refocus.refocus_schedule(*lf.disparity_range(), settings.refocus)
            _write_levels(train.create_group(lf.name), lf, alphas, margin)
            done += 1
            bar.update(done, f"{lf.name} ({len(alphas)} levels)")
            guard.raise_error()
        for name in settings.val_scenes:
            if name == "synthetic":
                lf = synthetic.generate_light_field(VAL_SYNTHETIC_SEED, _synthetic_config(settings),
                                                    textures or None, name="synthetic_val")
            else:
                lf = data_folder.load_scene(name, settings.data_dir)
            _write_levels(val.create_group(lf.name), lf, [0.0], margin)
            done += 1
            bar.update(done, f"{lf.name} (validation)")
            guard.raise_error()


@dataclasses.dataclass
class CachedLevel:
    """One refocus level of a cached scene: shift ``alpha`` (px), its
    :class:`epi.EPIStacks` and float32 (H, W) ``label`` = gt - alpha (NaN unlabelled)."""

    alpha: float
    stacks: epi.EPIStacks
    label: np.ndarray


@dataclasses.dataclass
class CachedScene:
    """One cached scene in memory.

    Attributes:
        name: the scene's name.
        kind: its :class:`sources.SourceKind`, decided when the cache was built.
        levels: its :class:`CachedLevel` s (one for a validation scene).
        shape: (H, W) of its views.
        margin: the patch margin its stacks are padded by.
        centre_rows: (lo, hi) rows patches may be centred on (a scene with a
            held-out region), or None for every row a patch fits around.
        centres: for a partial GT, the flat indices (y * W + x) of the
            labelled pixels patches may be centred on; else None.
    """

    name: str
    kind: SourceKind
    levels: list
    shape: tuple
    margin: int
    centre_rows: tuple | None = None
    centres: np.ndarray | None = None

    @classmethod
    def from_stacks(cls, name: str, stacks: epi.EPIStacks, label: np.ndarray,
                    kind: SourceKind = SourceKind.GT, centres=None) -> "CachedScene":
        """A one-level, unrefocused scene (for data made in memory, not cached)."""
        return cls(name, kind, [CachedLevel(0.0, stacks, label)], stacks.shape, stacks.margin,
                   None, centres)


@dataclasses.dataclass
class Cache:
    """A patch cache in memory (:func:`load_cache`): ``train`` and ``val``
    lists of :class:`CachedScene`, and the file's ``attrs``."""

    train: list
    val: list
    attrs: dict

    def kinds(self) -> dict:
        """``{training scene name: kind}``."""
        return {scene.name: scene.kind for scene in self.train}


def labelled_centres(label: np.ndarray, margin: int, centre_rows=None) -> np.ndarray:
    """Sorted int64 flat indices of the labelled pixels inside ``margin`` of
    every edge and within ``centre_rows``.

    Raises:
        CacheError: there is none.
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


def load_cache(path, input_y_order: str, expected_fingerprint: str | None = None) -> Cache:
    """Read the whole cache into memory.

    Args:
        path: the cache file.
        input_y_order: the reading model's view order (``ModelConfig.input_y_order``).
        expected_fingerprint: refuse a cache whose fingerprint differs.

    Raises:
        CacheError: missing, truncated, corrupt, of another format, or stale.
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
            train, val = ([_read_scene(path, split, name, group, margin, input_y_order)
                           for name, group in f[split].items()] for split in ("train", "val"))
    except CacheError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise CacheError(f"{path}: truncated or corrupt cache file ({exc}); delete it to rebuild") from None
    if not train:
        raise CacheError(f"{path}: cache holds no training scene")
    return Cache(train, val, attrs)


def _read_scene(path: Path, split: str, name: str, group: h5py.Group, margin: int,
                order: str) -> CachedScene:
    rows = group.attrs.get("centre_rows")
    rows = None if rows is None else tuple(int(r) for r in rows)
    kind = SourceKind(str(group.attrs["kind"]))
    levels = [CachedLevel(float(level.attrs["alpha"]),
                          epi.EPIStacks(_verified(level, "rows"), _verified(level, "cols"),
                                        margin, order), _verified(level, "label"))
              for _, level in sorted(group.items())]
    _refuse_degenerate(path, f"{split}/{name}", kind, levels)
    label = levels[-1].label            # every level's label is gt - alpha: the same pixels
    centres = labelled_centres(label, margin, rows) if kind is SourceKind.PARTIAL else None
    return CachedScene(name, kind, levels, label.shape, margin, rows, centres)


def _refuse_degenerate(path: Path, where: str, kind: SourceKind, levels: list) -> None:
    """Refuse what no build writes, whatever the checksums say (all zeros sum
    to zero): constant views, or no finite label where ``kind`` has labels.

    Raises:
        CacheError: naming the file, the scene and what is wrong.
    """
    for level in levels:
        for name in ("rows", "cols"):
            array = getattr(level.stacks, name)
            if array.size and array.min() == array.max():
                raise CacheError(f"{path}: {where}: every value of {name} is "
                                 f"{array.flat[0]} (a damaged or unfinished build); delete it "
                                 "to rebuild")
        if kind is not SourceKind.NONE and not np.isfinite(level.label).any():
            raise CacheError(f"{path}: {where}: no finite label in a scene with GT; "
                             "delete it to rebuild")


def _verified(group: h5py.Group, name: str) -> np.ndarray:
    """A dataset read with HDF5's Fletcher-32 check of every chunk.

    Raises:
        CacheError: the dataset has no checksum (a file this project did not
            write), or a chunk fails its check.
    """
    dataset = group[name]
    if not dataset.fletcher32:
        raise CacheError(f"{group.file.filename}: {dataset.name} carries no checksum; delete "
                         "the cache to rebuild it")
    try:
        return dataset[...]
    except OSError as exc:
        raise CacheError(f"{group.file.filename}: {dataset.name} fails its checksum, the file is "
                         f"damaged ({exc}); delete it to rebuild") from None


def ensure_cache(path, settings: CacheSettings, log=print, expected: str | None = None,
                 scenes: dict | None = None) -> Path:
    """:func:`build_cache` unless ``path`` holds a cache of fingerprint ``expected``
    (default: the settings')."""
    path = Path(path)
    if expected is None:
        scenes = training_scenes(settings) if scenes is None else scenes
        expected = fingerprint(settings, scenes)
    if path.is_file():
        if _read_fingerprint(path) == expected:
            return path
        log(f"cache: {path} is stale (settings or data changed): rebuilding")
    return build_cache(path, settings, log=log, expected=expected, scenes=scenes)


def _read_fingerprint(path: Path) -> str:
    try:
        with h5py.File(path, "r") as f:
            value = f.attrs.get("fingerprint")
    except OSError as exc:
        raise CacheError(f"{path}: truncated or corrupt cache file ({exc}); delete it to rebuild") from None
    if value is None:
        raise CacheError(f"{path}: not an EPI-ORM patch cache (no fingerprint)")
    return value.decode() if isinstance(value, bytes) else str(value)
