"""EPI-ORM (Li et al., BMVC 2020) in Keras 3: load a model, predict a light field.

    import epi_orm_keras
    model = epi_orm_keras.load("epi_orm_hci")
    result = epi_orm_keras.predict(model, "hci_dataset/training/cotton", tta=True)

``result.disparity`` is the (H, W) map, ``result.confidence`` (with ``tta``)
where to trust it. Importing the package does not import Keras, so the
backend is still chosen by ``KERAS_BACKEND`` (or the CLIs' ``--backend``);
the model classes register with Keras when Keras is imported, after which
``keras.saving.load_model`` opens every ``.keras`` file this project writes.
"""

import importlib
import importlib.abc
import importlib.util
import sys

__version__ = "0.2.0"

_EXPORTS = {
    "load": ("weights", "load_model_file"),
    "predict": ("prediction", "predict"),
    "Prediction": ("prediction", "Prediction"),
    "EPIORM": ("model", "EPIORM"),
    "LightField": ("lightfield", "LightField"),
    "read_light_field": ("lightfield", "read_light_field"),
    "preset_names": ("presets", "preset_names"),
    "read_pfm": ("formats", "read_pfm"),
    "write_pfm": ("formats", "write_pfm"),
    "write_map": ("map_files", "write_map"),
    "read_png16": ("map_files", "read_png16"),
    "disparity_to_depth": ("geometry", "disparity_to_depth"),
    "point_cloud": ("geometry", "point_cloud"),
    "write_ply": ("geometry", "write_ply"),
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'epi_orm_keras' has no attribute {name!r}")
    module, attribute = _EXPORTS[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), attribute)


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))


def _register_classes() -> None:
    importlib.import_module(f"{__name__}.model")      # EPIORM and its layers register on import


class _RegisterOnKerasImport(importlib.abc.MetaPathFinder):
    """Registers the model classes right after ``keras`` is first imported."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "keras":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("keras")
        if spec is None or spec.loader is None:
            return spec
        execute = spec.loader.exec_module

        def exec_module(module):
            from .backends import _filtered_stderr

            with _filtered_stderr():        # TensorFlow's start-up lines, as the CLIs do
                execute(module)
            _after_keras(module)

        spec.loader.exec_module = exec_module
        return spec


def _after_keras(keras) -> None:
    """Probe TensorFlow's devices with their lines filtered (the CUDA probe
    prints at the first device use, whichever was imported first), register
    the model classes and apply :mod:`keras_fixes`."""
    from .backends import _filtered_stderr
    from .keras_fixes import cache_saving_skipsets

    if keras.backend.backend() == "tensorflow":
        with _filtered_stderr():
            import tensorflow as tf

            tf.config.list_physical_devices()
    _register_classes()
    cache_saving_skipsets()


if "keras" in sys.modules:
    _after_keras(sys.modules["keras"])
elif not any(isinstance(f, _RegisterOnKerasImport) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterOnKerasImport())
