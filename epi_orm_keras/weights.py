"""Loading weights: this project's Keras 3 files and the original's Keras-2 HDF5.

Name mapping between the original Keras-2 file and :func:`model.build_model`
(the one place it is written down):

* Weighted layers keep their original names (``S3_c21``, ``ORM_1x1_1_input_x``,
  ``S2_1_c10_new`` ...), so most weights map by name.
* The original nests ``layer2_*`` and ``layer_mid`` in Sequential models that
  Keras 2 auto-names (:data:`LEGACY_GROUPS`); their weights sit one group
  deeper (``model_weights/sequential_1/S2_1_c10_new/kernel:0``). Our model is
  flat; the loader reads the inner layer name from the weight name.
* The residual modules' BatchNormalization layers are unnamed in the original:
  Keras 2 calls them ``batch_normalization_1..12`` in creation order (branch x's
  six, then branch y's). We name them ``res1_BN1..6`` / ``res2_BN1..6`` and match
  them by that order (:func:`legacy_bn_order`).
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import h5py
import keras
import numpy as np

from .config import ModelConfig

LEGACY_GROUPS = {
    "sequential_1": "layer2 of branch x (S2_1_*)",
    "sequential_2": "layer2 of branch y (S2_2_*)",
    "sequential_3": "layer_mid of branch x (input_xcov_mid_*, input_xBN_mid_*)",
    "sequential_4": "layer_mid of branch y (input_ycov_mid_*, input_yBN_mid_*)",
}
"""Keras-2 auto-named Sequential groups of the original file and what they hold."""

_AUTO_BN = re.compile(r"^batch_normalization_(\d+)$")


def legacy_bn_order(cfg: ModelConfig = ModelConfig()) -> list[str]:
    """Our names of the residual BN layers, in Keras-2 auto-name order
    (``batch_normalization_1`` first)."""
    return ([f"res1_BN{i}" for i in range(1, cfg.res_blocks + 1)]
            + [f"res2_BN{i}" for i in range(1, cfg.res_blocks + 1)])


class WeightsError(ValueError):
    """A weights file that does not fit the model; the message names the file."""


@dataclasses.dataclass
class LegacyLoadReport:
    """What :func:`load_legacy_weights` did.

    Attributes:
        path: the file.
        loaded: model layer names that received weights.
        unused: file layers not used by the model (e.g. the auxiliary heads),
            with their group path.
        keras_version: the file's ``keras_version`` attribute, if any.
    """

    path: Path
    loaded: list
    unused: list
    keras_version: str | None = None

    def summary(self) -> str:
        text = f"{self.path}: loaded {len(self.loaded)} layers"
        if self.keras_version:
            text += f" (Keras {self.keras_version} file)"
        if self.unused:
            text += f"; not used: {', '.join(self.unused)}"
        return text


def _text(value) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def read_legacy_weights(path) -> tuple[dict, dict, str | None]:
    """Read every weight of a Keras-2 HDF5 file (full model or weights only).

    Returns:
        (weights, groups, keras_version): ``weights[layer][var] = ndarray`` with
        ``var`` like ``kernel`` or ``moving_mean``; ``groups[layer]`` the
        top-level group that held it.

    Raises:
        WeightsError: not an HDF5 file or not in the Keras-2 layout.
    """
    path = Path(path)
    try:
        handle = h5py.File(path, "r")
    except FileNotFoundError:
        raise WeightsError(f"{path}: weights file not found") from None
    except OSError as exc:
        raise WeightsError(f"{path}: not a readable HDF5 file ({exc})") from None
    with handle:
        root = handle["model_weights"] if "model_weights" in handle else handle
        if "layer_names" not in root.attrs:
            raise WeightsError(f"{path}: not a Keras-2 weights file (no 'layer_names' attribute "
                               f"on {root.name})")
        version = handle.attrs.get("keras_version")
        weights, groups = {}, {}
        for group_name in (_text(n) for n in root.attrs["layer_names"]):
            group = root[group_name]
            for weight_name in (_text(n) for n in group.attrs.get("weight_names", [])):
                parts = weight_name.split("/")
                layer = parts[-2] if len(parts) >= 2 else group_name
                var = parts[-1].split(":")[0]
                if weight_name not in group:
                    raise WeightsError(f"{path}: {group.name} lists {weight_name!r} but has no "
                                       "such dataset")
                weights.setdefault(layer, {})[var] = np.asarray(group[weight_name])
                groups[layer] = group_name
    return weights, groups, None if version is None else _text(version)


def load_legacy_weights(model: keras.Model, path, cfg: ModelConfig = ModelConfig()) -> LegacyLoadReport:
    """Load the original Keras-2 HDF5 weights into a model from :func:`build_model`.

    Maps by original layer name (nested Sequential groups included), the
    residual BN layers by Keras-2 auto-name order, checks every shape, and
    reports the file's layers the model did not use.

    Args:
        model: the target model (built with ``cfg``).
        path: ``model.hdf5`` (full model) or a weights-only file.
        cfg: the model's config (for the residual BN count).

    Returns:
        :class:`LegacyLoadReport`.

    Raises:
        WeightsError: listing every missing layer or variable and every shape
            mismatch; nothing is assigned in that case.
    """
    path = Path(path)
    weights, groups, version = read_legacy_weights(path)
    auto = sorted((name for name in weights if _AUTO_BN.match(name)),
                  key=lambda name: int(_AUTO_BN.match(name).group(1)))
    order = legacy_bn_order(cfg)
    renamed = dict(zip(order, auto))
    problems = []
    if auto and len(auto) != len(order):
        problems.append(f"expected {len(order)} auto-named residual BatchNormalization layers, "
                        f"found {len(auto)}: {auto}")
    assignments, used = [], set()
    for layer in model.layers:
        if not layer.weights:
            continue
        source = renamed.get(layer.name, layer.name)
        if source not in weights:
            problems.append(f"missing layer {layer.name!r}"
                            + (f" (file name {source!r})" if source != layer.name else ""))
            continue
        values = []
        for variable in layer.weights:
            array = weights[source].get(variable.name)
            if array is None:
                problems.append(f"missing {source}/{variable.name}")
            elif tuple(array.shape) != tuple(variable.shape):
                problems.append(f"shape mismatch for {layer.name}/{variable.name}: file "
                                f"{tuple(array.shape)}, model {tuple(variable.shape)}")
            else:
                values.append(array)
        used.add(source)
        assignments.append((layer, values))
    if problems:
        raise WeightsError(f"{path}: cannot load into {model.name}:\n  " + "\n  ".join(problems))
    for layer, values in assignments:
        layer.set_weights(values)
    unused = [f"{groups[name]}/{name}" if groups[name] != name else name
              for name in weights if name not in used]
    return LegacyLoadReport(path=path, loaded=[layer.name for layer, _ in assignments],
                            unused=unused, keras_version=version)


def is_legacy_file(path) -> bool:
    """True for a Keras-2 HDF5 file (full model or weights only)."""
    try:
        with h5py.File(path, "r") as handle:
            root = handle["model_weights"] if "model_weights" in handle else handle
            return "layer_names" in root.attrs
    except OSError:
        return False


CONFIG_SUFFIX = ".config.json"


def config_path_for(weights_path) -> Path:
    """Sidecar JSON of a ``.weights.h5`` file (``x.weights.h5`` -> ``x.config.json``)."""
    weights_path = Path(weights_path)
    stem = weights_path.name.removesuffix(".weights.h5").removesuffix(".keras")
    return weights_path.with_name(stem + CONFIG_SUFFIX)


def save_config(cfg: ModelConfig, weights_path) -> Path:
    """Write the model config next to a weights file (atomically)."""
    from .io import write_atomic

    target = config_path_for(weights_path)
    write_atomic(target, json.dumps({"model": cfg.to_dict()}, indent=2).encode())
    return target


def load_model_file(path, cfg: ModelConfig | None = None):
    """Build a ready model from any supported weights file.

    * ``.keras``: the full native model (``safe_mode=True``).
    * ``.weights.h5``: weights for :func:`build_model` with ``cfg``, or the
      config in the sidecar ``.config.json`` when ``cfg`` is None.
    * anything else in the Keras-2 layout (``model.hdf5``): the legacy loader.

    Returns:
        (model, cfg, report): ``report`` is a :class:`LegacyLoadReport` or None.

    Raises:
        WeightsError: the file is missing or does not fit the architecture.
    """
    from .model import build_model
    from . import layers  # noqa: F401  (registers OrientedRelation for .keras files)

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    if path.suffix == ".keras":
        try:
            model = keras.saving.load_model(path, safe_mode=True, compile=False)
        except Exception as exc:
            raise WeightsError(f"{path}: cannot load Keras model: {exc}") from None
        return model, cfg, None
    if cfg is None:
        sidecar = config_path_for(path)
        cfg = (ModelConfig.from_dict(json.loads(sidecar.read_text())["model"])
               if sidecar.is_file() else ModelConfig())
    model = build_model(cfg)
    if is_legacy_file(path):
        return model, cfg, load_legacy_weights(model, path, cfg)
    try:
        model.load_weights(path)
    except Exception as exc:
        raise WeightsError(f"{path}: weights do not fit the model {cfg}: {exc}") from None
    return model, cfg, None
