"""The EPI-ORM network (paper Sec. 3.2-3.3, Fig. 2) as a registered Keras model.

Two branches (``input_x``, ``input_y``, each (B, 9, 29, 3)) meet in a merge
block that predicts the centre pixel's disparity (B, 1, 1, 1). The authors'
Keras-2 code, function by function:

================================  ==============================================
original (define_epi and helpers)  this module
================================  ==============================================
``define_epi(9, 29, 128)``        :class:`EPIORM` (defaults = the paper's network)
ORM ``(x, f, h, w, name, crop)``  :func:`apply_orm`: two 1x1 ``Conv2D``
                                  ``ORM_1x1_1_<name>``/``ORM_1x1_2_<name>`` and
                                  :class:`~epi_orm_keras.layers.OrientedRelation`
                                  (the relation product, ReLU, concatenation;
                                  the original's Lambda layers)
Sequential ``layer2_1``/``_2``    :func:`apply_layer2`: four 2x2 conv blocks
                                  ``S2_1_*``/``S2_2_*`` (9x29 -> 1x21)
Sequential ``layer_mid``          :func:`apply_layer_mid`: three 1x2 conv blocks
                                  ``input_xcov_mid_*`` (1x21 -> 1x15)
second ORM (``input_x_mid``)      :func:`apply_orm` with ``crop_centre_row=False``
``res_block_1``/``_2``            :func:`apply_residual_module`: 1x1 conv
                                  ``res1_1x1_new``, six 1x2 residual blocks whose
                                  skip is the input cropped to its centre
                                  (1x15 -> 1x3)
merge (``mid_merged`` ...)        end of :meth:`EPIORM.__init__`: concatenation,
                                  1x2 conv block ``s3_last_c5``/``c6``, 1x1
                                  ``S3_c21`` (2 x filters), 1x1 ``loss_output``
commented-out auxiliary heads     :func:`apply_aux_head` (``aux_heads=True``, the
                                  released three-output file)
================================  ==============================================

Every weighted layer carries its original name, so the authors' weights load
by name; how the Keras-2 file's layout differs is :mod:`epi_orm_keras.weights`'.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import keras

from .config import ModelConfig
from .layers import OrientedRelation
from .plan import dtype_policy_scope

ORM_INIT_STDDEV = 0.05
"""TruncatedNormal stddev of the ORM's (and auxiliary heads') 1x1 convolutions."""


@dataclasses.dataclass(frozen=True)
class BranchNames:
    """Original layer-name parts of one branch (x or y)."""

    input: str      # input_x / input_y: also the ORM and layer_mid prefix
    layer2: str     # S2_1_ / S2_2_
    res: str        # res1_ / res2_


BRANCHES = (BranchNames("input_x", "S2_1_", "res1_"), BranchNames("input_y", "S2_2_", "res2_"))

AUX_HEAD_NAMES = {
    "input_x": ("S3_c_1_last", "S_3_relu1_last", "S3_c2_last", "S_3_BN_last", "S3_relu2_last",
                "S1_last_c1", "S1_last_relu", "S1_last_c2"),
    "input_y": ("S3_c1_last_new", "S3_relu1_last_new", "S3_c2_last_", "S_3_BN_last_",
                "S3_relu2_last_", "S2_last_c1", "S2_last_relu", "S2_last_c2"),
}
"""Layer names of the auxiliary heads of the released three-output model."""


def _orm_init():
    return keras.initializers.TruncatedNormal(mean=0.0, stddev=ORM_INIT_STDDEV)


BN_EPSILON = 1e-3
BN_MOMENTUM = 0.99
"""Keras-2 ``BatchNormalization`` defaults, which the original uses."""

BN_MODES = ("layer", "frozen", "folded")
"""How a block's BN is built: "layer", Keras' BN; "frozen", the same not
trainable, so inference mode in training too (fine-tuning, ``--freeze-bn``);
"folded", absent (:func:`inference.fold_batch_norm` fills the convolution)."""


def apply_conv_block(x, filters: int, kernel, names, initializer="glorot_uniform",
                     batch_norm="layer"):
    """Conv-ReLU-Conv-BN-ReLU, 'valid' padding (the paper's convolutional block).

    Args:
        x: (B, h, w, C).
        filters: output channels.
        kernel: (kh, kw), (2, 2) or (1, 2).
        names: (conv1, relu1, conv2, bn, relu2) layer names.
        initializer: None-argument initialiser factory of both convolutions'
            kernels and biases; "glorot_uniform": Keras' defaults.
        batch_norm: a :data:`BN_MODES` entry, or ``{BN name: mode}`` ("layer" elsewhere).

    Returns:
        (B, h - 2 kh + 2, w - 2 kw + 2, filters).
    """
    conv1, relu1, conv2, bn, relu2 = names
    mode = batch_norm.get(bn, "layer") if isinstance(batch_norm, Mapping) else batch_norm
    extra = {} if initializer == "glorot_uniform" else {
        "kernel_initializer": initializer(), "bias_initializer": initializer()}
    x = keras.layers.Conv2D(filters, kernel, padding="valid", name=conv1, **extra)(x)
    x = keras.layers.Activation("relu", name=relu1)(x)
    x = keras.layers.Conv2D(filters, kernel, padding="valid", name=conv2, **extra)(x)
    if mode in ("layer", "frozen"):
        x = keras.layers.BatchNormalization(axis=-1, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, name=bn,
                  trainable=mode != "frozen")(x)
    elif mode != "folded":
        raise ValueError(f"batch_norm must be one of {BN_MODES}, got {mode!r} for {bn!r}")
    return keras.layers.Activation("relu", name=relu2)(x)


def apply_orm(x, filters: int, name: str, crop_centre_row: bool):
    """Oriented Relation Module (Sec. 3.3) on (B, h, w, C): two 1x1 projections
    and :class:`layers.OrientedRelation`, named ``ORM_*_<name>``.

    Returns:
        (B, h, w, C + w) with ``crop_centre_row`` (the first ORM), else (B, h, w, C + h w).
    """
    u = keras.layers.Conv2D(filters, 1, kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=f"ORM_1x1_1_{name}")(x)
    v = keras.layers.Conv2D(filters, 1, kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=f"ORM_1x1_2_{name}")(x)
    return OrientedRelation(crop_centre_row=crop_centre_row, name=f"ORM_{name}")([x, u, v])


def apply_layer2(x, filters: int, blocks: int, prefix: str, batch_norm="layer"):
    """``layer2_*``: 2x2 conv blocks (original Sequential ``sequential_1/2``)."""
    for i in range(blocks):
        first = f"{prefix}c1{i}_new" if i == 0 else f"{prefix}c1{i}"
        x = apply_conv_block(x, filters, (2, 2), (first, f"{prefix}relu1{i}", f"{prefix}c2_{i}",
                                                  f"{prefix}BN{i}", f"{prefix}relu2_{i}"),
                             batch_norm=batch_norm)
    return x


def apply_layer_mid(x, filters: int, blocks: int, prefix: str, batch_norm="layer"):
    """``layer_mid``: 1x2 conv blocks (original Sequential ``sequential_3/4``)."""
    for i in range(1, blocks + 1):
        a, b = 2 * i - 1, 2 * i
        x = apply_conv_block(x, filters, (1, 2), (
            f"{prefix}cov_mid_c{a}", f"{prefix}relu_mid_{a}", f"{prefix}cov_mid_c{b}",
            f"{prefix}BN_mid_{i}", f"{prefix}relu_mid_{b}"), batch_norm=batch_norm)
    return x


def apply_residual_module(x, filters: int, blocks: int, prefix: str, batch_norm="layer"):
    """Residual module: 1x1 conv + ReLU, then residual blocks whose skip is
    the input sliced to its centre (Cropping2D ((0, 0), (1, 1)))."""
    x = keras.layers.Conv2D(filters, 1, name=f"{prefix}1x1_new")(x)
    x = keras.layers.Activation("relu", name=f"{prefix}relu0")(x)
    for i in range(1, blocks + 1):
        shortcut = keras.layers.Cropping2D(((0, 0), (1, 1)), name=f"{prefix}slice{i}")(x)
        x = apply_conv_block(x, filters, (1, 2), (
            f"{prefix}c{2 * i - 1}", f"{prefix}relu{2 * i - 1}", f"{prefix}c{2 * i}",
            f"{prefix}BN{i}", f"{prefix}relu{2 * i}"), batch_norm=batch_norm)
        x = keras.layers.Add(name=f"{prefix}add{i}")([x, shortcut])
    return x


def apply_aux_head(x, filters: int, names, batch_norm="layer"):
    """Auxiliary head of the released three-output model on the first ORM output: (B, h, w - 4, 1)."""
    conv1, relu1, conv2, bn, relu2, conv3, relu3, out = names
    x = apply_conv_block(x, filters, (1, 2), (conv1, relu1, conv2, bn, relu2),
                         initializer=_orm_init, batch_norm=batch_norm)
    x = keras.layers.Conv2D(filters, (1, 2), kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=conv3)(x)
    x = keras.layers.Activation("relu", name=relu3)(x)
    return keras.layers.Conv2D(1, (1, 2), kernel_initializer=_orm_init(),
                               bias_initializer=_orm_init(), name=out, dtype="float32")(x)


def apply_branch(x, cfg: ModelConfig, names: BranchNames, batch_norm="layer"):
    """(features (B, 1, 3, f), first ORM output or None) of one branch."""
    first = None
    if cfg.use_orm:
        x = first = apply_orm(x, cfg.filters, names.input, crop_centre_row=True)
    x = apply_layer2(x, cfg.filters, cfg.layer2_blocks, names.layer2, batch_norm)
    x = apply_layer_mid(x, cfg.filters, cfg.mid_blocks, names.input, batch_norm)
    if cfg.use_orm:
        x = apply_orm(x, cfg.filters, f"{names.input}_mid", crop_centre_row=False)
    return apply_residual_module(x, cfg.filters, cfg.res_blocks, names.res, batch_norm), first


def _normalise_batch_norm(batch_norm):
    """``batch_norm`` as a JSON-able value: a mode string, or a plain dict."""
    if isinstance(batch_norm, Mapping):
        bad = {name: mode for name, mode in batch_norm.items() if mode not in BN_MODES}
        if bad:
            raise ValueError(f"batch_norm modes must be in {BN_MODES}, got {bad}")
        return {str(name): str(mode) for name, mode in batch_norm.items()}
    if batch_norm not in BN_MODES:
        raise ValueError(f"batch_norm must be one of {BN_MODES} or a mapping, got {batch_norm!r}")
    return str(batch_norm)


@keras.saving.register_keras_serializable(package="epi_orm")
class EPIORM(keras.Model):
    """EPI-ORM (the authors' ``define_epi``); ``get_config`` holds every argument.

    Args:
        n_views, patch_width, channels, filters, use_orm, aux_heads,
        layer2_blocks, mid_blocks, res_blocks, input_y_order:
            :class:`~epi_orm_keras.config.ModelConfig`'s fields; the defaults
            are the paper's network (2,387,201 parameters).
        batch_norm: a :data:`BN_MODES` entry, or ``{BN name: mode}``.
        dtype: the layers' dtype policy (e.g. "mixed_bfloat16"); None: the
            global policy.
        **kwargs: ``name`` (default "epi_orm"), ``trainable``.

    Inputs ``input_x``, ``input_y``: (B, n_views, patch_width, channels).
    Output: (B, 1, 1, 1) float32 under any policy; with ``aux_heads``
    [aux_x (B, 9, 25, 1), aux_y (B, 9, 25, 1), disparity].
    """

    # Defaults are ModelConfig's (a dataclass field's default is its class attribute).
    def __init__(self, n_views=ModelConfig.n_views, patch_width=ModelConfig.patch_width,
                 channels=ModelConfig.channels, filters=ModelConfig.filters,
                 use_orm=ModelConfig.use_orm, aux_heads=ModelConfig.aux_heads,
                 layer2_blocks=ModelConfig.layer2_blocks, mid_blocks=ModelConfig.mid_blocks,
                 res_blocks=ModelConfig.res_blocks, input_y_order=ModelConfig.input_y_order,
                 batch_norm="layer", dtype=None, **kwargs):
        cfg = ModelConfig(n_views=n_views, patch_width=patch_width, channels=channels,
                          filters=filters, use_orm=use_orm, aux_heads=aux_heads,
                          layer2_blocks=layer2_blocks, mid_blocks=mid_blocks,
                          res_blocks=res_blocks, input_y_order=input_y_order)
        if cfg.aux_heads and not cfg.use_orm:
            raise ValueError("ModelConfig(aux_heads=True) needs use_orm=True: the heads sit on "
                             "the first ORM outputs")
        batch_norm = _normalise_batch_norm(batch_norm)
        policy = keras.dtype_policies.get(dtype or keras.config.dtype_policy().name).name
        with dtype_policy_scope(policy):             # every layer of the graph in this policy
            inputs, outputs = self._graph(cfg, batch_norm)
        kwargs.setdefault("name", "epi_orm")
        super().__init__(inputs=inputs, outputs=outputs, **kwargs)
        self._model_config = cfg
        self._batch_norm = batch_norm
        self._policy = policy

    @staticmethod
    def _graph(cfg: ModelConfig, batch_norm):
        """(inputs, outputs) of the network (the class docstring)."""
        shape = (cfg.n_views, cfg.patch_width, cfg.channels)
        inputs = [keras.Input(shape=shape, name=names.input) for names in BRANCHES]
        features, firsts = [], []
        for x, names in zip(inputs, BRANCHES):
            feat, first = apply_branch(x, cfg, names, batch_norm)
            features.append(feat)
            firsts.append(first)
        x = keras.layers.Concatenate(name="mid_merged")(features)
        x = apply_conv_block(x, cfg.filters, (1, 2), ("s3_last_c5", "S3_relu1_last_5",
                                                      "s3_last_c6", "S3_BN_last_3",
                                                      "S3_relu1_last_6"), batch_norm=batch_norm)
        x = keras.layers.Conv2D(2 * cfg.filters, 1, name="S3_c21")(x)
        x = keras.layers.Activation("relu", name="S3_relu_1")(x)
        outputs = keras.layers.Conv2D(1, 1, name="loss_output", dtype="float32")(x)
        if cfg.aux_heads:
            aux = [apply_aux_head(first, cfg.filters, AUX_HEAD_NAMES[names.input], batch_norm)
                   for first, names in zip(firsts, BRANCHES)]
            outputs = [aux[0], aux[1], outputs]
        return inputs, outputs

    input_loss = None
    """``input_loss(x, y, y_pred) -> (B,)``, a study's loss of the inputs used
    by :meth:`compute_loss` in place of the compiled one (set by
    ``optimizer.compile_model``); not saved."""

    def compute_loss(self, x=None, y=None, y_pred=None, sample_weight=None, training=True):
        """Keras' ``compute_loss``, or the mean of :attr:`input_loss` when one is set."""
        if self.input_loss is None:
            return super().compute_loss(x=x, y=y, y_pred=y_pred, sample_weight=sample_weight,
                                        training=training)
        total = keras.ops.mean(self.input_loss(x, y, y_pred))
        for extra in self.losses:             # layer-added losses, as Keras' own would add
            total = total + keras.ops.cast(extra, total.dtype)
        return total

    @property
    def model_config(self) -> ModelConfig:
        """The architecture as a :class:`ModelConfig`."""
        return self._model_config

    @property
    def policy(self) -> str:
        """The layers' dtype policy (the output layer is float32 in any)."""
        return self._policy

    @property
    def batch_norm(self):
        """The ``batch_norm`` argument: a mode string or ``{BN name: mode}``."""
        return self._batch_norm

    def get_config(self) -> dict:
        batch_norm = self._batch_norm
        return {"name": self.name, "trainable": self.trainable, **self._model_config.to_dict(),
                "batch_norm": dict(batch_norm) if isinstance(batch_norm, Mapping) else batch_norm,
                "dtype": self._policy}

    @classmethod
    def from_config(cls, config):
        return cls(**config)

    @classmethod
    def from_preset(cls, preset: str = "epi_orm_hci") -> "EPIORM":
        """The model of a bundled preset name or a preset folder, as keras-hub's.

        Raises:
            PresetError: an unknown name, or a folder that is not a preset.
        """
        from .presets import find_preset, load_preset

        return load_preset(find_preset(preset), cls)

    def save_to_preset(self, preset_dir, metadata: dict | None = None):
        """Write this model as a preset folder (:func:`presets.save_preset`)."""
        from .presets import save_preset

        return save_preset(self, preset_dir, metadata)


def build_model(cfg: ModelConfig = ModelConfig(), batch_norm="layer", dtype=None) -> EPIORM:
    """:class:`EPIORM` for a :class:`ModelConfig` (see there for ``batch_norm``, ``dtype``)."""
    return EPIORM(**cfg.to_dict(), batch_norm=batch_norm, dtype=dtype)


def weighted_layer_names(model: keras.Model) -> list[str]:
    """Names of the layers that hold weights, in graph order."""
    return [layer.name for layer in model.layers if layer.weights]


def config_from_model(model: keras.Model) -> ModelConfig:
    """The :class:`ModelConfig` of an :class:`EPIORM`.

    Raises:
        TypeError: ``model`` is not an :class:`EPIORM`.
    """
    if not isinstance(model, EPIORM):
        raise TypeError(f"model {model.name!r} is a {type(model).__name__}, not an EPIORM; "
                        "build it with epi_orm_keras.model.EPIORM / build_model")
    return model.model_config


def batch_norm_layers(model: keras.Model) -> list:
    """The model's BatchNormalization layers, in graph order."""
    return [layer for layer in model.layers if isinstance(layer, keras.layers.BatchNormalization)]


def has_batch_norm(model: keras.Model) -> bool:
    """True if the model holds BatchNormalization layers (is not fully folded)."""
    return bool(batch_norm_layers(model))
