"""Run in a subprocess with KERAS_BACKEND set: load weights, predict, save.

usage: python backend_predict.py WEIGHTS INPUTS.npz OUT.npy FILTERS
"""

import sys

import numpy as np


def main(argv):
    weights, inputs, out, filters = argv
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    import keras

    model = build_model(ModelConfig(filters=int(filters)))
    model.load_weights(weights)
    data = np.load(inputs)
    pred = model.predict([data["x"], data["y"]], verbose=0)
    np.save(out, np.asarray(pred, dtype=np.float32))
    print(keras.backend.backend())


if __name__ == "__main__":
    main(sys.argv[1:])
