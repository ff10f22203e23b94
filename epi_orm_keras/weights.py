"""Loading models: this project's ``.keras`` files and the original's Keras-2 HDF5.

Name mapping between the original Keras-2 file and :func:`model.build_model`
(the one place it is written down):

* Weighted layers keep their original names (``S3_c21``, ``ORM_1x1_1_input_x``,
  ``S2_1_c10_new`` ...), so most weights map by name.
* The original nests ``layer2_*`` and ``layer_mid`` in Sequential models that
  Keras 2 auto-names (``sequential_1..4`` in Keras
  2.2/2.3, ``sequential``, ``sequential_1..3`` in tf.keras; any other group name
  works too). Their weights sit one group deeper
  (``model_weights/sequential_1/S2_1_c10_new/kernel:0``) and carry the inner
  layer's name, which is what the loader reads. Our model is flat.
* The residual modules' twelve BatchNormalization layers are unnamed in the
  original. Keras 2.2/2.3 auto-names them ``batch_normalization_1..12``,
  tf.keras ``batch_normalization``, ``batch_normalization_1..11`` (both in
  creation order: branch x's six, then branch y's). We name them
  ``res1_BN1..6`` / ``res2_BN1..6``; ``resK_BNi`` follows the convolution
  ``resK_c{2i}``. A full-model file's ``model_config`` names each BN's input
  layer, so the loader matches them by that convolution; a weights-only file
  has no graph, so they are matched by the auto-name's number
  (:func:`legacy_bn_order`).
* The auxiliary heads of the released three-output file (:data:`model.AUX_HEAD_NAMES`)
  load into a model built with ``aux_heads=True`` and are reported as unused
  otherwise.

The released file also implies a patch layout: the authors' test script feeds
it ``input_y`` bottom view first (:data:`config.KERAS2_DEFAULT_ORDER`), so
:func:`load_model_file` returns that order for a Keras-2 file.
"""

from __future__ import annotations

import dataclasses
import json
import re
import warnings
import zipfile
from pathlib import Path

import h5py
import keras
import numpy as np

from .config import KERAS2_DEFAULT_ORDER, ModelConfig, check_input_y_order

_AUTO_BN = re.compile(r"^batch_normalization(?:_(\d+))?$")

MAX_LISTED_PROBLEMS = 12
"""A mismatch message lists this many problems, then a count of the rest."""


def _auto_bn_number(name: str) -> int:
    """0 for ``batch_normalization``, n for ``batch_normalization_n``."""
    return int(_AUTO_BN.match(name).group(1) or 0)


def legacy_bn_order(cfg: ModelConfig = ModelConfig()) -> list[str]:
    """Our names of the residual BN layers in Keras-2 creation order (the order
    of the auto-names' numbers)."""
    return ([f"res1_BN{i}" for i in range(1, cfg.res_blocks + 1)]
            + [f"res2_BN{i}" for i in range(1, cfg.res_blocks + 1)])


def residual_bn_inputs(cfg: ModelConfig = ModelConfig()) -> dict[str, str]:
    """``{our residual BN name: the convolution it follows}``, e.g.
    ``res1_BN1 -> res1_c2`` (:func:`model.apply_residual_module`)."""
    return {name: f"{name.split('_BN')[0]}_c{2 * int(name.split('_BN')[1])}"
            for name in legacy_bn_order(cfg)}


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
        bn_matching: how the auto-named residual BN layers were matched:
            "graph" (by the convolution before each, from ``model_config``) or
            "auto-name order" (weights-only files).
    """

    path: Path
    loaded: list
    unused: list
    keras_version: str | None = None
    bn_matching: str = "graph"

    def summary(self) -> str:
        text = f"{self.path}: loaded {len(self.loaded)} layers"
        if self.keras_version:
            text += f" (Keras {self.keras_version} file)"
        text += f"; residual BN matched by {self.bn_matching}"
        if self.unused:
            text += f"; not used: {', '.join(self.unused)}"
        return text


def _text(value) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _check_file(path) -> int:
    """The size of ``path``; :class:`WeightsError` unless it is an existing, non-empty file."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    size = path.stat().st_size
    if size == 0:
        raise WeightsError(f"{path}: empty file (0 bytes), not a weights file")
    return size


def check_hdf5(path) -> Path:
    """Raise :class:`WeightsError` unless ``path`` is an existing, non-empty HDF5 file."""
    path = Path(path)
    size = _check_file(path)
    if not h5py.is_hdf5(path):
        with open(path, "rb") as handle:
            head = handle.read(8)
        raise WeightsError(f"{path}: not an HDF5 file ({size} bytes, starting {head!r}); "
                           "expected a Keras-2 .hdf5 (or a .keras file)")
    return path


def _problem_list(path, model_name: str, problems: list) -> str:
    shown = problems[:MAX_LISTED_PROBLEMS]
    text = f"{path}: cannot load into {model_name}: {len(problems)} problem(s):\n  "
    text += "\n  ".join(shown)
    if len(problems) > len(shown):
        text += f"\n  ... and {len(problems) - len(shown)} more"
    return text


def _bn_inputs_from_config(handle) -> dict[str, str] | None:
    """``{file BN name: its input layer}`` for auto-named BN layers, from a
    full-model file's ``model_config``; None when the file has no usable graph."""
    raw = handle.attrs.get("model_config")
    if raw is None:
        return None
    try:
        config = json.loads(_text(raw))
        layers = config["config"]["layers"]
    except (ValueError, KeyError, TypeError):
        return None
    inputs = {}
    for layer in layers:
        if layer.get("class_name") != "BatchNormalization" or not _AUTO_BN.match(layer["name"]):
            continue
        try:
            inputs[layer["name"]] = layer["inbound_nodes"][0][0][0]
        except (KeyError, IndexError, TypeError):
            return None
    return inputs or None


def read_legacy_weights(path) -> tuple[dict, dict, str | None, dict | None]:
    """Read every weight of a Keras-2 HDF5 file (full model or weights only).

    Returns:
        (weights, groups, keras_version, bn_inputs): ``weights[layer][var] =
        ndarray`` with ``var`` like ``kernel`` or ``moving_mean``;
        ``groups[layer]`` the top-level group that held it; ``bn_inputs`` the
        input layer of each auto-named BN layer from ``model_config``, or None.

    Raises:
        WeightsError: empty, not HDF5, or not in the Keras-2 layout.
    """
    path = check_hdf5(path)
    try:
        handle = h5py.File(path, "r")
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
            if group_name not in root:
                raise WeightsError(f"{path}: layer_names lists {group_name!r} but the file has "
                                   "no such group")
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
        bn_inputs = _bn_inputs_from_config(handle)
    return weights, groups, None if version is None else _text(version), bn_inputs


def _match_residual_bn(weights: dict, bn_inputs: dict | None, cfg: ModelConfig, problems: list):
    """``({our BN name: file layer name}, method)`` for the residual BN layers."""
    auto = [name for name in weights if _AUTO_BN.match(name)]
    if not auto:
        return {}, "name"
    wanted = residual_bn_inputs(cfg)
    if bn_inputs is not None and set(auto) <= set(bn_inputs):
        by_input = {}
        for name in auto:
            by_input.setdefault(bn_inputs[name], []).append(name)
        renamed = {}
        for ours, conv in wanted.items():
            found = by_input.get(conv, [])
            if len(found) == 1:
                renamed[ours] = found[0]
            else:
                problems.append(f"expected one auto-named BatchNormalization after {conv!r} "
                                f"(our {ours!r}), found {len(found)}: {found}")
        return renamed, "graph"
    auto.sort(key=_auto_bn_number)
    order = legacy_bn_order(cfg)
    if len(auto) != len(order):
        problems.append(f"expected {len(order)} auto-named residual BatchNormalization layers, "
                        f"found {len(auto)}: {auto}")
    return dict(zip(order, auto)), "auto-name order"


def load_legacy_weights(model: keras.Model, path, cfg: ModelConfig = ModelConfig()) -> LegacyLoadReport:
    """Load the original Keras-2 HDF5 weights into a model from :func:`build_model`.

    Maps by original layer name (Sequential groups of any name included), the
    residual BN layers by the convolution before each (full-model files) or by
    auto-name number (weights-only files), checks every shape, and reports
    the file's layers the model did not use.

    Args:
        model: the target model (built with ``cfg``).
        path: ``model.hdf5`` (full model) or a weights-only file.
        cfg: the model's config (for the residual BN count).

    Returns:
        :class:`LegacyLoadReport`.

    Raises:
        WeightsError: listing the first :data:`MAX_LISTED_PROBLEMS` missing
            layers or variables and shape mismatches and a count of the rest;
            nothing is assigned in that case.
    """
    path = Path(path)
    weights, groups, version, bn_inputs = read_legacy_weights(path)
    problems = []
    renamed, method = _match_residual_bn(weights, bn_inputs, cfg, problems)
    unmatched = set(legacy_bn_order(cfg)) - set(renamed) if method == "graph" else set()
    assignments, used = [], set()
    for layer in model.layers:
        if not layer.weights or layer.name in unmatched:   # already reported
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
        raise WeightsError(_problem_list(path, model.name, problems))
    for layer, values in assignments:
        layer.set_weights(values)
    unused = [f"{groups[name]}/{name}" if groups[name] != name else name
              for name in weights if name not in used]
    return LegacyLoadReport(path=path, loaded=[layer.name for layer, _ in assignments],
                            unused=unused, keras_version=version, bn_matching=method)


def is_legacy_file(path) -> bool:
    """True for a Keras-2 HDF5 file (full model or weights only)."""
    try:
        with h5py.File(path, "r") as handle:
            root = handle["model_weights"] if "model_weights" in handle else handle
            return "layer_names" in root.attrs
    except OSError:
        return False


def load_model_file(path, input_y_order: str | None = None, aux_heads: bool = False,
                    report=None):
    """A ready :class:`~epi_orm_keras.model.EPIORM` from a preset or a model file.

    * a preset name (``"epi_orm_hci"``) or preset folder (:mod:`presets`).
    * ``.keras``: this project's models (training checkpoints, ``best.keras``,
      the bundled weights), loaded with ``safe_mode=True``; the file's config
      holds the architecture and the ``input_y`` order.
    * an HDF5 file in the Keras-2 layout (the authors' ``model.hdf5``, full
      model or weights only): the paper's architecture with their weights
      (:func:`load_legacy_weights`).

    Args:
        path: the preset name, preset folder or model file.
        input_y_order: override of the ``input_y`` view order
            (:data:`config.INPUT_Y_ORDERS`). None: the file's own; "bottom-first"
            for a Keras-2 file, the way the authors' test script feeds it.
        aux_heads: Keras-2 files only: build the released three-output model
            (else its auxiliary heads are reported as unused).
        report: called with the :class:`LegacyLoadReport` of a Keras-2 file
            (what was loaded, what the file holds beyond the model), or None.

    Returns:
        The :class:`~epi_orm_keras.model.EPIORM`; its ``model_config`` holds
        the architecture and the ``input_y`` order to cut patches in.

    Raises:
        WeightsError: the file is missing, empty, not a ``.keras`` / Keras-2
            file, not an EPI-ORM model, or does not fit the architecture.
    """
    from . import layers  # noqa: F401  (registers the project's layers for .keras files)
    from .model import EPIORM, build_model

    from .presets import PresetError, load_preset, preset_folder

    if input_y_order is not None:
        check_input_y_order(input_y_order, "--input-y-order")
    try:
        folder = preset_folder(path)
        if folder is not None:
            return _with_order(load_preset(folder, EPIORM), input_y_order)
    except PresetError as exc:
        raise WeightsError(str(exc)) from None
    path = Path(path)
    if path.suffix == ".keras":
        _check_file(path)
        if not zipfile.is_zipfile(path):
            raise WeightsError(f"{path}: not a complete .keras file (a .keras file is a zip "
                               "archive; this one is truncated or damaged)")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = keras.saving.load_model(path, safe_mode=True, compile=False)
        except Exception as exc:
            raise WeightsError(f"{path}: cannot load Keras model: {_short(exc)}") from None
        if not isinstance(model, EPIORM):
            raise WeightsError(f"{path}: holds a {type(model).__name__} named {model.name!r}, "
                               "not an EPI-ORM model (epi_orm>EPIORM)")
        return _with_order(model, input_y_order)
    check_hdf5(path)
    if not is_legacy_file(path):
        raise WeightsError(f"{path}: an HDF5 file without the Keras-2 layout (no layer_names): "
                           "EPI-ORM models are .keras files or the authors' Keras-2 .hdf5")
    cfg = ModelConfig(aux_heads=aux_heads, input_y_order=input_y_order or KERAS2_DEFAULT_ORDER)
    model = build_model(cfg)
    loaded = load_legacy_weights(model, path, cfg)
    if report is not None:
        report(loaded)
    return model


def _with_order(model, input_y_order: str | None):
    """``model``, rebuilt with ``input_y_order`` when that is given and differs."""
    if input_y_order is None or input_y_order == model.model_config.input_y_order:
        return model
    relabelled = type(model).from_config({**model.get_config(), "input_y_order": input_y_order})
    relabelled.set_weights(model.get_weights())
    return relabelled


def _short(exc: Exception, limit: int = 600) -> str:
    """An exception's message cut to ``limit`` characters (Keras' can run to
    kilobytes: it prints the target variable's values)."""
    text = " ".join(str(exc).split("Target variable:")[0].split())   # one paragraph
    return text if len(text) <= limit else text[:limit] + f" ... [{len(text) - limit} more characters]"
