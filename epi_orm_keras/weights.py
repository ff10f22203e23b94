"""Loading models: this project's ``.keras`` files, presets and the original's Keras-2 HDF5.

How a Keras-2 file maps onto :class:`model.EPIORM` (its one home):

* Weighted layers keep their original names, so most weights map by name.
* ``layer2_*`` and ``layer_mid`` sit in auto-named Sequential groups
  (``sequential_1..4``, or tf.keras' ``sequential``, ``sequential_1..3``; any
  name works): their weights are one group deeper, under the inner layer's name.
* The residual modules' twelve BN layers are unnamed in the original
  (``batch_normalization_1..12``, or tf.keras' ``batch_normalization``,
  ``_1..11``, in creation order); ours are ``res1_BN1..6`` / ``res2_BN1..6``,
  ``resK_BNi`` after ``resK_c{2i}``. They are matched by the convolution
  before each (a full-model file's graph) or by the auto-name's number
  (weights only: :func:`legacy_bn_order`).
* The released file's auxiliary heads load into ``aux_heads=True`` models.
* The authors' test script feeds ``input_y`` bottom view first, so a Keras-2
  file loads in :data:`config.KERAS2_DEFAULT_ORDER`.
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
from .errors import EpiOrmError

_AUTO_BN = re.compile(r"^batch_normalization(?:_(\d+))?$")

MAX_LISTED_PROBLEMS = 12
"""A mismatch message lists this many problems, then a count of the rest."""


def _auto_bn_number(name: str) -> int:
    """0 for ``batch_normalization``, n for ``batch_normalization_n``."""
    return int(_AUTO_BN.match(name).group(1) or 0)


def legacy_bn_order(cfg: ModelConfig = ModelConfig()) -> list[str]:
    """Our residual BN names in Keras-2 creation order (the auto-names' numbers')."""
    return ([f"res1_BN{i}" for i in range(1, cfg.res_blocks + 1)]
            + [f"res2_BN{i}" for i in range(1, cfg.res_blocks + 1)])


def residual_bn_inputs(cfg: ModelConfig = ModelConfig()) -> dict[str, str]:
    """``{our residual BN name: the convolution it follows}`` (``res1_BN1 -> res1_c2``)."""
    return {name: f"{name.split('_BN')[0]}_c{2 * int(name.split('_BN')[1])}"
            for name in legacy_bn_order(cfg)}


class WeightsError(EpiOrmError, ValueError):
    """A weights file that does not fit the model; the message names the file."""


@dataclasses.dataclass
class LegacyLoadReport:
    """What :func:`load_legacy_weights` did: the ``loaded`` layer names, the
    file's ``unused`` layers (group paths), its ``keras_version`` and the
    residual BNs' ``bn_matching`` ("graph" or "auto-name order")."""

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
    """Every weight of a Keras-2 HDF5 file (full model or weights only).

    Returns:
        (weights[layer][var] ndarray, groups[layer] its top-level group,
        keras_version, bn_inputs (:func:`_bn_inputs_from_config`)).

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
    """Load a Keras-2 HDF5 file (full model or weights only) into ``model``
    (built with ``cfg``) by the module's mapping, every shape checked.

    Returns:
        :class:`LegacyLoadReport`.

    Raises:
        WeightsError: missing layers or variables, or shape mismatches (the
            first :data:`MAX_LISTED_PROBLEMS` listed); nothing is assigned.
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
    """An :class:`~epi_orm_keras.model.EPIORM` whose config holds its view order.

    Args:
        path: a preset name or folder, a ``.keras`` file (``safe_mode``), or
            a Keras-2 HDF5 file (the authors' ``model.hdf5``, or weights only).
        input_y_order: None (the file's own), or an order to override it.
        aux_heads: Keras-2 files only: build the released three-output model.
        report: None, or called with a Keras-2 file's :class:`LegacyLoadReport`.

    Raises:
        WeightsError: the file is missing, empty, of another kind, not an
            EPI-ORM model, or does not fit the architecture.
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
    """An exception's message cut to ``limit`` characters (Keras' prints whole tensors)."""
    text = " ".join(str(exc).split("Target variable:")[0].split())   # one paragraph
    return text if len(text) <= limit else text[:limit] + f" ... [{len(text) - limit} more characters]"
