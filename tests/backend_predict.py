"""Run in a subprocess with KERAS_BACKEND set: load weights, predict, train one step.

usage: python backend_predict.py WEIGHTS INPUTS.npz OUT.npz FILTERS

OUT.npz holds ``pred`` (inference outputs), ``loss`` (the MAE of one
``train_on_batch`` against the inputs' ``labels``, BN in training mode) and
``pred_after`` (inference after that step). The step is plain SGD: RMSprop's
first step is sign-like, so gradients that are zero up to rounding (the
biases of convolutions followed by BN) would get full-size updates of random
sign and the comparison would measure rounding, not the backends. Then two
steps of the project's own optimizer and schedule (RMSprop, cosine with
warm-up), as training takes them (run as a script only); it prints their
count and the backend.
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
    model.compile(optimizer=keras.optimizers.SGD(learning_rate=1e-6), loss="mae")
    loss = model.train_on_batch([data["x"], data["y"]], data["labels"])
    after = model.predict([data["x"], data["y"]], verbose=0)
    np.savez(out, pred=np.asarray(pred, np.float32), loss=np.float32(np.asarray(loss).reshape(-1)[0]),
             pred_after=np.asarray(after, np.float32))
    return model, data


def own_steps(model, data):
    """Two steps as training takes them, then their count and the backend."""
    from epi_orm_keras.config import TrainConfig
    from epi_orm_keras.optimizer import compile_model, learning_rate_of
    import keras

    compile_model(model, learning_rate_of(TrainConfig(lr_schedule="cosine", lr_warmup=1,
                                                      total_steps=10)))
    for _ in range(2):
        model.train_on_batch([data["x"], data["y"]], data["labels"])
    print("steps", int(model.optimizer.iterations))
    print(keras.backend.backend())


if __name__ == "__main__":
    own_steps(*main(sys.argv[1:]))
