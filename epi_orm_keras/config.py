"""Configuration dataclasses: every size the original hard-codes lives here.

The defaults reproduce the original EPI-ORM (``define_epi(9, 29, 128)``,
paper Sec. 3 and 4.1): 9 views per EPI, 29-pixel wide patches, 128 filters.
"""

from __future__ import annotations

import dataclasses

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

TRAINING_ORDER = "top-first"
"""Order of every patch this project trains on (and of its own weights)."""

KERAS2_DEFAULT_ORDER = "bottom-first"
"""Default order for an original Keras-2 file: its test script's layout."""


def check_input_y_order(value: str, owner: str = "input_y_order") -> str:
    """Return ``value`` if it is one of :data:`INPUT_Y_ORDERS`, else raise ValueError."""
    if value not in INPUT_Y_ORDERS:
        raise ValueError(f"{owner} must be one of {sorted(INPUT_Y_ORDERS)}, got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class PatchConfig:
    """Geometry of one EPI patch pair (paper Sec. 3.1).

    Attributes:
        n_views: views per EPI (the patch height), 9 on the HCI benchmark.
        width: patch width in pixels (29); odd so that a centre pixel exists.
        channels: colour channels (3, RGB).
        input_y_order: view order of the vertical patch, one of
            :data:`INPUT_Y_ORDERS` ("top-first", the training layout).
    """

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
    """Hyper-parameters of the EPI-ORM network (the authors' ``define_epi``, paper Sec. 3.2-3.3).

    Attributes:
        n_views: EPI patch height (9).
        patch_width: EPI patch width (29).
        channels: input colour channels (3).
        filters: filters of every convolution (128); the merge block's 1x1
            layer ``S3_c21`` uses ``2 * filters``.
        use_orm: False gives the paper's Baseline (no Oriented Relation Module).
        aux_heads: True adds the two auxiliary heads of the released
            three-output model (outputs: aux_x, aux_y, disparity).
        layer2_blocks: 2x2 convolutional blocks of ``layer2_*`` (4).
        mid_blocks: 1x2 convolutional blocks of ``layer_mid`` (3).
        res_blocks: residual blocks of the residual module (6).
        input_y_order: the vertical patch's view order these weights expect
            (:data:`INPUT_Y_ORDERS`); not part of the graph, saved with the
            weights so that inference cuts patches the way training did.
    """

    n_views: int = 9
    patch_width: int = 29
    channels: int = 3
    filters: int = dataclasses.field(default=128, metadata={
        "help": "filters of every convolution", "min": 1})
    use_orm: bool = dataclasses.field(default=True, metadata={
        "help": "the paper's Baseline (no Oriented Relation Module)", "flags": ("--no-orm",)})
    aux_heads: bool = False
    layer2_blocks: int = 4
    mid_blocks: int = 3
    res_blocks: int = 6
    input_y_order: str = dataclasses.field(default=TRAINING_ORDER, metadata={
        "help": "view order of the vertical EPI patch input_y; with --init-weights "
                "the default yields to the file's own order", "choices": tuple(INPUT_Y_ORDERS)})

    def __post_init__(self):
        for field in ("n_views", "patch_width", "channels", "filters"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelConfig.{field} must be a positive integer, got {value!r}")
        check_input_y_order(self.input_y_order, "ModelConfig.input_y_order")
        # Each 2x2 block removes 2 rows and 2 columns, each 1x2 block 2 columns,
        # the merge block 1 column: the network must end on exactly 1x1.
        height = self.n_views - 2 * self.layer2_blocks
        width = (self.patch_width - 2 * self.layer2_blocks - 2 * self.mid_blocks
                 - 2 * self.res_blocks - 2)
        if height != 1 or width != 1:
            raise ValueError(
                "ModelConfig does not reduce the patch to 1x1: n_views="
                f"{self.n_views}, patch_width={self.patch_width}, layer2_blocks="
                f"{self.layer2_blocks}, mid_blocks={self.mid_blocks}, res_blocks="
                f"{self.res_blocks} end at {height}x{width} (need n_views = "
                "2*layer2_blocks+1 and patch_width = 2*(layer2_blocks+mid_blocks+"
                "res_blocks)+3)"
            )

    @property
    def patch(self) -> PatchConfig:
        """The matching :class:`PatchConfig`."""
        return PatchConfig(n_views=self.n_views, width=self.patch_width, channels=self.channels,
                           input_y_order=self.input_y_order)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig fields {unknown}; known: {sorted(known)}")
        return cls(**values)
