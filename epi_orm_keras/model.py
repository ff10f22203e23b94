"""The EPI-ORM network (ORIGINAL.md ``define_epi``; paper Sec. 3.2, Fig. 2).

Two branches (horizontal EPI ``input_x``, vertical EPI ``input_y``), each:
ORM -> four 2x2 conv blocks (``layer2``) -> three 1x2 conv blocks
(``layer_mid``) -> ORM -> residual module (1x1 conv, six 1x2 residual blocks with
centre-sliced skips); then the merge block predicts the centre pixel's
disparity, output (1, 1, 1).

Every weighted layer carries its original name, so the authors' Keras-2 weights
load by name (:mod:`epi_orm_keras.weights`). The original's Sequential groups
are flattened into the functional graph; the two things that differ from the
Keras-2 file layout are written down in ``weights.LEGACY_GROUPS`` and
``weights.LEGACY_BN_ORDER``.
"""

from __future__ import annotations

import dataclasses

import keras

from .config import ModelConfig
from .layers import OrientedRelation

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


def apply_conv_block(x, filters: int, kernel, names, initializer="glorot_uniform"):
    """Conv-ReLU-Conv-BN-ReLU (the paper's convolutional block).

    Args:
        x: (B, h, w, C) tensor.
        filters: output channels.
        kernel: (kh, kw), (2, 2) or (1, 2); 'valid' padding, stride 1.
        names: (conv1, relu1, conv2, bn, relu2) layer names.
        initializer: kernel and bias initialiser of both convolutions
            (default: Keras' glorot_uniform kernels, zero biases).

    Returns:
        (B, h - kh*2 + 2, w - kw*2 + 2, filters).
    """
    conv1, relu1, conv2, bn, relu2 = names
    extra = {} if initializer == "glorot_uniform" else {
        "kernel_initializer": initializer(), "bias_initializer": initializer()}
    x = keras.layers.Conv2D(filters, kernel, padding="valid", name=conv1, **extra)(x)
    x = keras.layers.Activation("relu", name=relu1)(x)
    x = keras.layers.Conv2D(filters, kernel, padding="valid", name=conv2, **extra)(x)
    x = keras.layers.BatchNormalization(axis=-1, momentum=0.99, epsilon=1e-3, name=bn)(x)
    return keras.layers.Activation("relu", name=relu2)(x)


def apply_orm(x, filters: int, name: str, crop_centre_row: bool):
    """Oriented Relation Module (Sec. 3.3): two 1x1 projections and the relation.

    Args:
        x: (B, h, w, C).
        filters: channels of the 1x1 projections.
        name: original name suffix (``input_x``, ``input_x_mid``, ...).
        crop_centre_row: True for the first ORM (centre-row relations).

    Returns:
        (B, h, w, C + w) if cropping else (B, h, w, C + h*w).
    """
    u = keras.layers.Conv2D(filters, 1, kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=f"ORM_1x1_1_{name}")(x)
    v = keras.layers.Conv2D(filters, 1, kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=f"ORM_1x1_2_{name}")(x)
    return OrientedRelation(crop_centre_row=crop_centre_row, name=f"ORM_{name}")([x, u, v])


def apply_layer2(x, filters: int, blocks: int, prefix: str):
    """``layer2_*``: 2x2 conv blocks (original Sequential ``sequential_1/2``)."""
    for i in range(blocks):
        first = f"{prefix}c1{i}_new" if i == 0 else f"{prefix}c1{i}"
        x = apply_conv_block(x, filters, (2, 2), (first, f"{prefix}relu1{i}", f"{prefix}c2_{i}",
                                                  f"{prefix}BN{i}", f"{prefix}relu2_{i}"))
    return x


def apply_layer_mid(x, filters: int, blocks: int, prefix: str):
    """``layer_mid``: 1x2 conv blocks (original Sequential ``sequential_3/4``)."""
    for i in range(1, blocks + 1):
        a, b = 2 * i - 1, 2 * i
        x = apply_conv_block(x, filters, (1, 2), (
            f"{prefix}cov_mid_c{a}", f"{prefix}relu_mid_{a}", f"{prefix}cov_mid_c{b}",
            f"{prefix}BN_mid_{i}", f"{prefix}relu_mid_{b}"))
    return x


def apply_residual_module(x, filters: int, blocks: int, prefix: str):
    """Residual module: 1x1 conv + ReLU, then residual blocks whose skip is
    the input sliced to its centre (Cropping2D ((0, 0), (1, 1)))."""
    x = keras.layers.Conv2D(filters, 1, name=f"{prefix}1x1_new")(x)
    x = keras.layers.Activation("relu", name=f"{prefix}relu0")(x)
    for i in range(1, blocks + 1):
        shortcut = keras.layers.Cropping2D(((0, 0), (1, 1)), name=f"{prefix}slice{i}")(x)
        x = apply_conv_block(x, filters, (1, 2), (
            f"{prefix}c{2 * i - 1}", f"{prefix}relu{2 * i - 1}", f"{prefix}c{2 * i}",
            f"{prefix}BN{i}", f"{prefix}relu{2 * i}"))
        x = keras.layers.Add(name=f"{prefix}add{i}")([x, shortcut])
    return x


def apply_aux_head(x, filters: int, names):
    """Auxiliary head of the released three-output model, on the first ORM output:
    two 1x2 conv blocks' worth of layers ending in one channel, (B, h, w-4, 1)."""
    conv1, relu1, conv2, bn, relu2, conv3, relu3, out = names
    x = apply_conv_block(x, filters, (1, 2), (conv1, relu1, conv2, bn, relu2),
                         initializer=_orm_init)
    x = keras.layers.Conv2D(filters, (1, 2), kernel_initializer=_orm_init(),
                            bias_initializer=_orm_init(), name=conv3)(x)
    x = keras.layers.Activation("relu", name=relu3)(x)
    return keras.layers.Conv2D(1, (1, 2), kernel_initializer=_orm_init(),
                               bias_initializer=_orm_init(), name=out, dtype="float32")(x)


def apply_branch(x, cfg: ModelConfig, names: BranchNames):
    """One branch from its input patch to the residual module's output (B, 1, 3, f).

    Returns:
        (features, first ORM output or None).
    """
    first = None
    if cfg.use_orm:
        x = first = apply_orm(x, cfg.filters, names.input, crop_centre_row=True)
    x = apply_layer2(x, cfg.filters, cfg.layer2_blocks, names.layer2)
    x = apply_layer_mid(x, cfg.filters, cfg.mid_blocks, names.input)
    if cfg.use_orm:
        x = apply_orm(x, cfg.filters, f"{names.input}_mid", crop_centre_row=False)
    return apply_residual_module(x, cfg.filters, cfg.res_blocks, names.res), first


def build_model(cfg: ModelConfig = ModelConfig()) -> keras.Model:
    """Build EPI-ORM.

    Args:
        cfg: :class:`ModelConfig`; the default is the paper's network
            (2,387,201 parameters).

    Returns:
        ``keras.Model`` named ``epi_orm`` with inputs ``input_x``, ``input_y``
        (B, 9, 29, 3) and output ``loss_output`` (B, 1, 1, 1) (float32 under
        any dtype policy); with ``cfg.aux_heads`` the outputs are
        [aux_x (B, 9, 25, 1), aux_y (B, 9, 25, 1), disparity (B, 1, 1, 1)].
    """
    shape = (cfg.n_views, cfg.patch_width, cfg.channels)
    inputs = [keras.Input(shape=shape, name=names.input) for names in BRANCHES]
    features, firsts = [], []
    for x, names in zip(inputs, BRANCHES):
        feat, first = apply_branch(x, cfg, names)
        features.append(feat)
        firsts.append(first)
    x = keras.layers.Concatenate(name="mid_merged")(features)
    x = apply_conv_block(x, cfg.filters, (1, 2), ("s3_last_c5", "S3_relu1_last_5", "s3_last_c6",
                                                  "S3_BN_last_3", "S3_relu1_last_6"))
    x = keras.layers.Conv2D(2 * cfg.filters, 1, name="S3_c21")(x)
    x = keras.layers.Activation("relu", name="S3_relu_1")(x)
    output = keras.layers.Conv2D(1, 1, name="loss_output", dtype="float32")(x)
    outputs = output
    if cfg.aux_heads:
        if not cfg.use_orm:
            raise ValueError("ModelConfig(aux_heads=True) needs use_orm=True: the heads sit on "
                             "the first ORM outputs")
        aux = [apply_aux_head(first, cfg.filters, AUX_HEAD_NAMES[names.input])
               for first, names in zip(firsts, BRANCHES)]
        outputs = [aux[0], aux[1], output]
    return keras.Model(inputs=inputs, outputs=outputs, name="epi_orm")


def weighted_layer_names(model: keras.Model) -> list[str]:
    """Names of the layers that hold weights, in graph order."""
    return [layer.name for layer in model.layers if layer.weights]


def disparity_output(predictions):
    """The disparity from a model's output(s): the last output, squeezed to (B,)."""
    if isinstance(predictions, (list, tuple)):
        predictions = predictions[-1]
    return keras.ops.reshape(predictions, (-1,))
