"""The time of a ``.keras`` save and load of the model, with
:func:`epi_orm_keras.keras_fixes.cache_saving_skipsets` in effect and
without it (Keras' own path):

    python -m benchmarks.saving --filters 4 --repeats 5

Prints the median seconds of each; the model is compiled and its optimizer
built, so the file holds the optimizer's state, as a checkpoint does.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def _median_seconds(call, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--filters", type=int, default=70, help="the paper's model: 70")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    import keras
    from keras.src.backend.common import global_state

    from epi_orm_keras import keras_fixes
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model

    model = build_model(ModelConfig(filters=args.filters))
    compile_model(model, 1e-4)
    model.optimizer.build(model.trainable_variables)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.keras"
        for obj_type in keras_fixes.SKIPSET_TYPES:          # Keras' own path first
            global_state.set_global_attribute(keras_fixes.SKIPSET_KEY.format(obj_type), None)
        for label in ("keras' own path", "skip sets cached"):
            save = _median_seconds(lambda: model.save(path), args.repeats)
            load = _median_seconds(lambda: keras.saving.load_model(path), args.repeats)
            print(f"{label}: save {save:.3f} s, load {load:.3f} s "
                  f"(filters {args.filters}, median of {args.repeats})")
            keras_fixes.cache_saving_skipsets()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
