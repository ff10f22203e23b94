"""Write a Keras-2.2.4-layout HDF5 file with h5py (test helper).

Independent of the project's loader: the layout is Keras 2's own, written out here.
``model_weights`` group with ``layer_names``; one group per top-level layer
with ``weight_names``; the layer2 / layer_mid Sequential models as groups
``sequential_1..4`` holding their inner layers; the residual BN layers under
their auto-names ``batch_normalization_1..12``.
"""

from __future__ import annotations

import json
import re

import h5py
import numpy as np

VAR_ORDER = {"Conv2D": ["kernel", "bias"],
             "BatchNormalization": ["gamma", "beta", "moving_mean", "moving_variance"]}


def keras2_group_of(name: str) -> str:
    """Top-level group of a layer in the original Keras-2 model."""
    if name.startswith("S2_1_"):
        return "sequential_1"
    if name.startswith("S2_2_"):
        return "sequential_2"
    if re.match(r"input_x(cov|BN)_mid", name):
        return "sequential_3"
    if re.match(r"input_y(cov|BN)_mid", name):
        return "sequential_4"
    return name


def keras2_layer_name(name: str) -> str:
    """Original name: residual BNs res1_BN<i> / res2_BN<i> -> batch_normalization_<n>."""
    m = re.match(r"res([12])_BN(\d+)$", name)
    if m:
        return f"batch_normalization_{(int(m.group(1)) - 1) * 6 + int(m.group(2))}"
    return name


def write_keras2_file(path, model, full_model=True, drop=(), reshape=None, extra_layers=None):
    """Write ``model``'s weights in the Keras-2 layout.

    Args:
        path: output file.
        model: a Keras 3 model from build_model (its weights are written).
        full_model: True writes a full-model file (``model_weights`` group and
            ``model_config``), False a weights-only file (groups at the root).
        drop: layer names (ours) to leave out.
        reshape: {layer name: new kernel shape} to corrupt a shape.
        extra_layers: {name: {var: array}} written as further top-level groups.
    """
    with h5py.File(path, "w") as f:
        f.attrs["keras_version"] = b"2.2.4"
        f.attrs["backend"] = b"tensorflow"
        if full_model:
            f.attrs["model_config"] = json.dumps({"class_name": "Model", "config": {}}).encode()
            root = f.create_group("model_weights")
        else:
            root = f
        groups = {}
        for layer in model.layers:
            if not layer.weights or layer.name in drop:
                continue
            name = keras2_layer_name(layer.name)
            group_name = keras2_group_of(name)
            group = groups.get(group_name)
            if group is None:
                group = groups[group_name] = root.create_group(group_name)
                group.attrs["weight_names"] = np.array([], dtype="S")
            names = list(group.attrs["weight_names"])
            kind = type(layer).__name__
            values = dict(zip([w.name for w in layer.weights], layer.get_weights()))
            for var in VAR_ORDER[kind]:
                array = values[var]
                if reshape and layer.name in reshape and var == "kernel":
                    array = np.zeros(reshape[layer.name], array.dtype)
                weight_name = f"{name}/{var}:0"
                group.create_dataset(weight_name, data=array)
                names.append(weight_name.encode())
            group.attrs["weight_names"] = np.array(names, dtype="S")
        for name, variables in (extra_layers or {}).items():
            group = groups[name] = root.create_group(name)
            names = []
            for var, array in variables.items():
                group.create_dataset(f"{name}/{var}:0", data=array)
                names.append(f"{name}/{var}:0".encode())
            group.attrs["weight_names"] = np.array(names, dtype="S")
        # Non-weighted layers are listed too in real files, with no weights.
        for plain in ("input_x", "input_y", "mid_merged"):
            group = root.create_group(plain)
            group.attrs["weight_names"] = np.array([], dtype="S")
            groups[plain] = group
        root.attrs["layer_names"] = np.array([n.encode() for n in groups], dtype="S")
