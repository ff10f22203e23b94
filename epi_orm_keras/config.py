"""Every setting and CLI default, Keras-free so that flags parse before the
backend is chosen. The defaults are the paper's (Sec. 3, 4.1): the network
``define_epi(9, 29, 128)``, its training recipe and patch cache. A field with
``help`` metadata is a flag (:mod:`epi_orm_keras.cli`); its help is its doc.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from . import plan
from .fields import config_problems
from .hci import EVAL_BORDER, NO_GT_SCENES
from .errors import EpiOrmError

INPUT_Y_ORDERS = {
    "top-first": "the authors' training layout (load_LF.py): input_y[i] from view row i",
    "bottom-first": "the authors' test-script layout (read_LF.py, np.rot90): input_y[i] from "
                    "view row V-1-i",
}
"""View orders of the vertical EPI ``input_y`` and where each comes from.

The original has both: its training code cuts the column views top view first,
its test script (the only code that uses the released ``model.hdf5``) cuts a
(29, 9) slice and rotates it, which reverses the view axis. Weights expect the
order they were trained with, so the order travels with the weights
(:attr:`ModelConfig.input_y_order`)."""

MAX_SEED = 2**32 - 1
"""The largest seed numpy's generators take."""

MAX_STEPS = 10**9
"""The largest step count a flag accepts (the paper's 750k is 0.075 % of it)."""

MAX_BATCH = 65536
"""The largest model batch a flag accepts (far above what fits in memory: the
memory check before work says what does)."""

MONITOR_METRIC = "badpix_0.07"
"""The metric whose validation score picks ``best.keras`` (the paper's headline)."""


def val_key(metric: str, scene: str | None = None) -> str:
    """The epoch-log key of a validation ``metric``, pooled or of one ``scene``."""
    return f"val_{metric}" if scene is None else f"val_{scene}_{metric}"


MONITOR = val_key(MONITOR_METRIC)
"""The default score that picks ``best.keras``: BadPix 0.07 over every validation pixel."""


VAL_BATCH = 1024
"""Model batch of validation and benchmark predictions on cut patches."""

TRAINING_ORDER = "top-first"
"""Order of every patch this project trains on (and of its own weights)."""

KERAS2_DEFAULT_ORDER = "bottom-first"
"""Default order for an original Keras-2 file: its test script's layout."""


def check_input_y_order(value: str, owner: str = "input_y_order") -> str:
    """Return ``value`` if it is one of :data:`INPUT_Y_ORDERS`, else raise ValueError."""
    if value not in INPUT_Y_ORDERS:
        raise ValueError(f"{owner} must be one of {sorted(INPUT_Y_ORDERS)}, got {value!r}")
    return value


def _known_fields(cls, values: dict) -> dict:
    """``values`` as a new dict; ValueError naming any key that is not a field of ``cls``."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}; known: {sorted(known)}")
    return dict(values)


@dataclasses.dataclass(frozen=True)
class PatchConfig:
    """Geometry of one EPI patch pair (paper Sec. 3.1): ``n_views`` (9) by an
    odd ``width`` (29) by ``channels`` (3), ``input_y`` in ``input_y_order``."""

    n_views: int = 9
    width: int = 29
    channels: int = 3
    input_y_order: str = TRAINING_ORDER

    def __post_init__(self):
        if self.width < 1 or self.width % 2 != 1:
            raise ValueError(f"PatchConfig.width must be a positive odd number, got {self.width}")
        if self.n_views < 1 or self.n_views % 2 != 1:
            raise ValueError(f"PatchConfig.n_views must be a positive odd number, got {self.n_views}")
        if self.channels < 1:
            raise ValueError(f"PatchConfig.channels must be >= 1, got {self.channels}")
        check_input_y_order(self.input_y_order, "PatchConfig.input_y_order")

    @property
    def margin(self) -> int:
        """Pixels on each side of the centre inside a patch (14 for width 29)."""
        return self.width // 2

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of one patch, (n_views, width, channels) = (9, 29, 3)."""
        return (self.n_views, self.width, self.channels)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of the EPI-ORM network (``define_epi``, Sec. 3.2-3.3).

    Attributes:
        n_views, patch_width, channels: the input patch (9, 29, 3).
        filters: of every convolution (``S3_c21``: twice as many).
        use_orm: False is the paper's Baseline.
        aux_heads: the released three-output model's two auxiliary heads.
        layer2_blocks, mid_blocks, res_blocks: blocks of ``layer2_*`` (4),
            ``layer_mid`` (3) and the residual module (6); the patch width
            follows them (:meth:`patch_width_for`).
        input_y_order: the view order the weights expect; not in the graph,
            saved with the weights so inference cuts patches as training did.
    """

    n_views: int = 9
    patch_width: int = 29
    channels: int = 3
    filters: int = dataclasses.field(default=128, metadata={
        "help": "filters of every convolution", "min": 1, "max": 1024})
    use_orm: bool = dataclasses.field(default=True, metadata={
        "help": "the paper's Baseline (no Oriented Relation Module)", "flags": ("--no-orm",)})
    aux_heads: bool = False
    layer2_blocks: int = 4
    mid_blocks: int = dataclasses.field(default=3, metadata={
        "help": "blocks of layer_mid; fewer make a shallower, faster network reading narrower "
                "patches (the patch width follows)", "min": 0, "max": 64})
    res_blocks: int = dataclasses.field(default=6, metadata={
        "help": "residual blocks of the residual module (the patch width follows)", "min": 0,
        "max": 64})
    input_y_order: str = dataclasses.field(default=TRAINING_ORDER, metadata={
        "help": "view order of the vertical EPI patch input_y; with --init-weights "
                "the default yields to the file's own order", "choices": tuple(INPUT_Y_ORDERS)})

    def __post_init__(self):
        for field in ("n_views", "patch_width", "channels", "filters"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelConfig.{field} must be a positive integer, got {value!r}")
        check_input_y_order(self.input_y_order, "ModelConfig.input_y_order")
        height = self.n_views - 2 * self.layer2_blocks
        fits = self.patch_width_for(self.layer2_blocks, self.mid_blocks, self.res_blocks)
        if height != 1 or self.patch_width != fits:
            raise ValueError(
                "ModelConfig does not reduce the patch to 1x1: n_views="
                f"{self.n_views}, patch_width={self.patch_width}, layer2_blocks="
                f"{self.layer2_blocks}, mid_blocks={self.mid_blocks}, res_blocks="
                f"{self.res_blocks} end at {height}x{self.patch_width - fits + 1} (need "
                f"n_views = 2*layer2_blocks+1 = {2 * self.layer2_blocks + 1} and patch_width "
                f"= {fits})"
            )

    @staticmethod
    def patch_width_for(layer2_blocks: int, mid_blocks: int, res_blocks: int) -> int:
        """The patch width the network reduces to exactly one pixel: each 2x2
        block removes 2 columns, each 1x2 block 2, the merge block 1 (29 for
        the paper's 4, 3 and 6)."""
        return 2 * (layer2_blocks + mid_blocks + res_blocks) + 3

    @property
    def patch(self) -> PatchConfig:
        """The matching :class:`PatchConfig`."""
        return PatchConfig(n_views=self.n_views, width=self.patch_width, channels=self.channels,
                           input_y_order=self.input_y_order)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        return cls(**_known_fields(cls, values))


EXPORTS = ("depth", "pointcloud")
"""What ``evaluate.py --export`` writes beside each disparity map."""

_FINGERPRINT_NEUTRAL_DEFAULTS = ("label_maps",)
"""Fields left out of :meth:`CacheSettings.to_json` at their defaults."""


@dataclasses.dataclass(frozen=True)
class CacheSettings:
    """Everything that decides a cache's contents (hashed into its fingerprint).

    ``extra_scenes`` is the seam through which a study adds training data;
    each scene's :class:`sources.SourceKind` comes from its files.
    ``patch_width`` must be the model's; the view order is the model's alone.
    """

    data_dir: str | None = dataclasses.field(default=None, metadata={
        "help": "HCI root; training uses additional/* with GT ($EPI_ORM_DATA when not given)"})
    refocus: int = dataclasses.field(default=8, metadata={
        "help": "EPIR levels per scene (0 = off)", "min": 0, "max": 64})
    synthetic: int = dataclasses.field(default=0, metadata={
        "help": "synthetic training light fields", "min": 0, "max": 1000})
    synthetic_seed: int = dataclasses.field(default=1000, metadata={
        "help": "seed of the first synthetic training scene", "min": 0, "max": MAX_SEED - 2000})
    synthetic_size: tuple = dataclasses.field(default=(512, 512), metadata={
        "help": "H W of the synthetic scenes", "nargs": 2, "min": 2 * EVAL_BORDER + 1,
        "max": 4096})
    val_scenes: tuple = dataclasses.field(default=("synthetic",), metadata={
        "help": "validation sources: 'synthetic' (a held-out synthetic scene) or scene names"})
    texture_scenes: tuple = dataclasses.field(default=NO_GT_SCENES,
                                              metadata={"help": "no-GT scenes whose centre "
                                                        "views texture the synthetic scenes "
                                                        "(none given: procedural textures)",
                                                        "nargs": "*"})
    holdout_scenes: tuple = dataclasses.field(default=(), metadata={
        "help": "training scenes whose bottom --holdout-rows rows are validated on instead "
                "(<scene>_holdout)", "nargs": "*"})
    holdout_rows: int = dataclasses.field(default=128, metadata={
        "help": "rows of each held-out region", "min": 1, "max": 4096})
    extra_scenes: tuple = dataclasses.field(default=(), metadata={
        "help": "further training scene folders (HCI layout): with a GT like additional/*; "
                "NaN in the GT marks unlabelled pixels, where no patch is centred",
        "nargs": "*"})
    label_maps: tuple = dataclasses.field(default=(), metadata={
        "help": "teacher labels: another method's published disparity maps <scene>.pfm (files or "
                "folders of them) labelling training scenes without GT under --data-dir; a map "
                "smaller than the views is centred (teacher.py)", "nargs": "*"})
    patch_width: int = ModelConfig.patch_width

    @property
    def margin(self) -> int:
        """Pixels each side of a patch's centre (14 for width 29)."""
        return self.patch_width // 2

    def to_json(self) -> str:
        values = dataclasses.asdict(self)
        for name in _FINGERPRINT_NEUTRAL_DEFAULTS:        # caches built before they existed stay valid
            if values[name] == getattr(CacheSettings, name):
                del values[name]
        return json.dumps(values, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> "CacheSettings":
        """Inverse of ``dataclasses.asdict`` (JSON lists back to tuples)."""
        values = _known_fields(cls, _without_removed(values, cls.__name__))
        for name in ("synthetic_size", "val_scenes", "texture_scenes", "holdout_scenes",
                     "extra_scenes", "label_maps"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)


LEGACY_KEYS = ("precision_reason", "backend_reason")
"""config.json keys of runs started before the execution plan: read, not kept
(a run's plan is decided again whenever it resumes)."""

REMOVED_OPTIONS = {
    "ema_momentum": "the weight average of --ema-momentum, an option removed after it "
                    "measured no gain (its code: commit 7c0b4b0)",
    "label_edge_px": "--label-edge-px, an option removed after it measured no gain (its "
                     "code: commit 7c0b4b0)",
}
"""Fields of earlier versions' config.json that are no longer options: a run
that left them at 0 (off) reads as if they never were; any other value is
refused with this reason."""


def _without_removed(values: dict, owner: str) -> dict:
    """``values`` less the :data:`REMOVED_OPTIONS` left off; TrainConfigError
    naming the option when one was on."""
    values = dict(values)
    for name, reason in REMOVED_OPTIONS.items():
        if values.pop(name, 0):
            raise TrainConfigError(f"{owner}.{name} is {reason}")
    return values


class TrainConfigError(EpiOrmError, ValueError):
    """A :class:`TrainConfig` that cannot run here (backend, monitor); names the field."""


def _flag(default, help, **meta):
    return dataclasses.field(default=default, metadata={"help": help, **meta})


@dataclasses.dataclass
class TrainConfig:
    """Training settings, saved as the run's config.json; the defaults are
    the paper's 150 x 5,000 = 750k steps of batch 128, RMSprop lr 1e-4, MAE."""

    run_dir: str = _flag("runs/epi_orm", "output folder of this run")
    cache: str | None = _flag(None, "patch cache file (None: <run-dir>/cache.h5)")
    epochs: int = _flag(150, "epochs", min=1, max=MAX_STEPS)
    steps_per_epoch: int = _flag(5000, "training steps per epoch", min=1, max=MAX_STEPS)
    total_steps: int | None = _flag(None, "total steps (None: epochs x steps per epoch)",
                                    flags=("--steps",), type=int, min=0, max=MAX_STEPS)
    batch_size: int = _flag(128, "training batch", min=1, max=MAX_BATCH)
    lr: float = _flag(1e-4, "RMSprop learning rate (the cosine schedule's peak); with --resume "
                            "a new value takes effect from the resumed step", positive=True,
                  max=100.0)
    lr_schedule: str = _flag("constant", "learning rate over the steps: constant (the original) "
                                         "or cosine (linear warm-up to --lr over --lr-warmup "
                                         "steps, then a cosine decay to --lr-final at the last "
                                         "step)", choices=("constant", "cosine"))
    lr_warmup: int = _flag(0, "warm-up steps of the cosine schedule", min=0, max=MAX_STEPS)
    lr_final: float = _flag(1e-6, "the cosine schedule's rate at the last step", min=0.0,
                            max=100.0)
    val_pixels: int = _flag(8192, "validation pixels per scene (0 = all)", min=0,
                            max=10_000_000)
    seed: int = _flag(0, "seed of the weights and of the batch stream", min=0, max=MAX_SEED)
    precision: str = _flag("auto", "compute precision: fp32 (the original's), bf16, or auto "
                                   "(bf16 where the CPU or GPU has bf16 matrix units and "
                                   "bf16 training on the backend learns as fp32 does; else "
                                   "fp32: plan.training_plan)",
                           choices=plan.PRECISIONS,
                           flags=("--precision", "--mixed-precision"))
    backend: str | None = _flag(plan.AUTO, "Keras backend, or auto: KERAS_BACKEND if set, "
                                              "else torch with torch.compile where that trains "
                                              "fastest and learns the same, else tensorflow",
                                choices=(*plan.BACKENDS, plan.AUTO), type=str)
    distribute: bool = _flag(False, "all local devices: MirroredStrategy (TF) / DataParallel (JAX)")
    jit_compile: str = _flag("auto", "compile the training step: auto (torch.compile under "
                                     f"torch when at least {plan.AUTO_COMPILE_STEPS:,} "
                                     "steps are left, XLA under TensorFlow on a GPU, jax.jit; "
                                     "plan.training_plan), on or off",
                             choices=plan.JIT_COMPILE_CHOICES)
    checkpoint_every: int = _flag(500, "steps between checkpoints", min=1, max=MAX_STEPS)
    init_weights: str | None = _flag(None, "start from the weights of this preset (epi_orm_hci), "
                                           "preset folder, .keras or Keras-2 .hdf5 file",
                                     type=str)
    bn_batches: int = _flag(100, "training batches over which BN statistics are recomputed "
                                 "before each validation (0 = the original's moving averages)",
                            min=0, max=100_000)
    monitor: str = _flag(MONITOR, "the validation score that picks best.keras: "
                                            "val_badpix_0.07 (all validation scenes pooled) "
                                            "or val_<scene>_badpix_0.07")
    freeze_bn: bool = _flag(False, "fine-tuning from --init-weights with every BN layer in "
                                   "inference mode: its statistics, scale and offset stay the "
                                   "file's (--bn-batches is then not used)")
    data: CacheSettings = dataclasses.field(default_factory=CacheSettings)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    plan: dict | None = None
    """The :class:`plan.ExecutionPlan` the process runs, as config.json records
    it (backend, precision, compile and their reasons); None until decided.
    The fields above hold the choices (``auto``), this what they became."""

    def __post_init__(self):
        if isinstance(self.data, dict):
            self.data = CacheSettings.from_dict(self.data)
        if isinstance(self.model, dict):
            self.model = ModelConfig.from_dict(self.model)
        problems = config_problems(self) + config_problems(self.data)
        if not problems and self.freeze_bn and self.init_weights is None:
            problems.append("TrainConfig.freeze_bn keeps the BN statistics of init_weights while "
                            "fine-tuning: it needs init_weights")
        if not problems and self.lr_schedule == "cosine" and self.lr_final > self.lr:
            problems.append(f"TrainConfig.lr_final ({self.lr_final:g}) must not exceed lr "
                            f"({self.lr:g}): the cosine schedule decays from lr to lr_final")
        if not problems and self.data.patch_width != self.model.patch_width:
            problems.append(f"TrainConfig.data.patch_width ({self.data.patch_width}) must equal "
                            f"model.patch_width ({self.model.patch_width}): the cache is cut "
                            "for the patches the model reads")
        if problems:
            raise TrainConfigError("; ".join(problems))

    @property
    def execution(self) -> "plan.ExecutionPlan":
        """:attr:`plan` as an :class:`plan.ExecutionPlan`.

        Raises:
            TrainConfigError: no plan decided yet.
        """
        if self.plan is None:
            raise TrainConfigError("TrainConfig.plan is not decided yet (plan.training_plan)")
        return plan.ExecutionPlan.from_dict(self.plan)

    @property
    def steps(self) -> int:
        return self.total_steps if self.total_steps is not None else self.epochs * self.steps_per_epoch

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`.

        Raises:
            ValueError: unknown or invalid fields.
        """
        values = {k: v for k, v in values.items()
                  if k not in ("run_id", "study", "study_settings", *LEGACY_KEYS)}
        return cls(**_known_fields(cls, _without_removed(values, cls.__name__)))


DEFAULT_EVAL_OUT = Path("outputs/eval")
"""Where evaluate.py writes when no --out is given."""


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    """Settings of ``evaluate.py``: its flags (generated by :mod:`epi_orm_keras.cli`),
    each field described by its help text. With no ``scene`` and no ``lf_dir``
    it evaluates cotton, or a synthetic scene when no dataset is found."""

    scene: tuple = dataclasses.field(default=(), metadata={
        "help": "scene names under --data-dir, or 'all' (none and no --lf-dir: cotton)"})
    lf_dir: tuple = dataclasses.field(default=(), metadata={
        "help": "light-field folders (HCI layout or NNNN_RR_CC.png captures)", "type": Path})
    data_dir: Path | None = dataclasses.field(default=None, metadata={
        "help": "HCI dataset root (default $EPI_ORM_DATA, ./hci_dataset or ../shared/hci_dataset)",
        "type": Path})
    weights: tuple = dataclasses.field(default=(), metadata={
        "help": "a preset name or folder, a .keras model or the original Keras-2 .hdf5; several "
                "are compared on the same scenes (none: the bundled preset epi_orm_hci)",
        "type": Path})
    input_y_order: str | None = dataclasses.field(default=None, metadata={
        "help": "view order of the vertical EPI patch, for every weights file (default: each "
                "file's own: top-first for this project's weights, the authors' training "
                "layout; bottom-first for a Keras-2 file, the layout of the authors' test "
                "script)", "choices": tuple(INPUT_Y_ORDERS), "type": str})
    out: Path | None = dataclasses.field(default=None, metadata={
        "help": f"output folder of evaluate's own: one holding other files, an input, the "
                f"working directory, a repository or home folder is refused (default: "
                f"{DEFAULT_EVAL_OUT}, or {DEFAULT_EVAL_OUT}_N, the first free, when it holds an "
                "earlier evaluation)", "type": Path})
    batch_size: int = dataclasses.field(default=512, metadata={
        "help": "model batch (512 keeps a 512x512 scene under 2 GB peak RSS)", "min": 1,
        "max": MAX_BATCH})
    precision: str = dataclasses.field(default="auto", metadata={
        "help": "compute precision: auto (bf16 where the CPU or GPU computes bf16 natively, "
                "else fp32; said at start), fp32 (the original's) or bf16",
        "choices": plan.PRECISIONS, "flags": ("--precision", "--mixed-precision")})
    backend: str | None = dataclasses.field(default=None, metadata={
        "help": "Keras backend (default: KERAS_BACKEND, else tensorflow)",
        "choices": plan.BACKENDS, "type": str})
    tta: bool = dataclasses.field(default=False, metadata={
        "help": "test-time augmentation: the median of the predictions for the 8 "
                "disparity-preserving symmetries of the light field (mirror, flip, transpose "
                "and their products); 8x the time. Off: the original's single prediction"})
    keep_batch_norm: bool = dataclasses.field(default=False, metadata={
        "help": "predict with the BN layers as trained instead of folded into the convolutions "
                "(same numbers to float rounding, slower)"})
    synthetic: bool = dataclasses.field(default=False, metadata={
        "help": "evaluate a generated synthetic scene with exact GT (also what runs when no "
                "dataset is found and no scene is named)"})
    synthetic_seed: int = dataclasses.field(default=0, metadata={
        "help": "seed of the synthetic scene", "min": 0, "max": MAX_SEED})
    no_progress: bool = dataclasses.field(default=False, metadata={"help": "no progress bar"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "remove the files an earlier evaluation wrote in --out first (its marker "
                "lists them; nothing else is ever removed); without it such an --out is "
                "refused, so that a folder never mixes two runs"})
    from_run: Path | None = dataclasses.field(default=None, metadata={
        "help": "with --submission: zip the maps of this earlier evaluation folder "
                "(disp_maps/, runtimes/) without predicting again", "type": Path})
    maps: tuple = dataclasses.field(default=(), metadata={
        "help": "other methods' published maps, scored beside the weights in the same table, "
                "JSON and figures: a benchmark submission (folder or zip of "
                "disp_maps/<scene>.pfm) or a folder of <scene>.pfm (a smaller map is centred)",
        "type": Path})
    formats: tuple = dataclasses.field(default=("png",), metadata={
        "help": "map files besides disp_maps/<scene>.pfm (and confidence/ under --tta): png "
                "(full-size colour over the scene's range), png16 (uint16, its mapping in a "
                ".json beside it), npy", "choices": ("pfm", "png", "png16", "npy")})
    export: tuple = dataclasses.field(default=(), metadata={
        "help": "also write each predicted map as depth/<scene>.pfm (metres, from "
                "parameters.cfg) and/or pointclouds/<scene>.ply (coloured by the centre view)",
        "choices": EXPORTS})
    submission: Path | None = dataclasses.field(default=None, metadata={
        "help": "also write the HCI benchmark's submission zip here (disp_maps/<scene>.pfm, "
                "runtimes/<scene>.txt), checked before it is written", "type": Path})
