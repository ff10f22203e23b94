"""Workarounds for defects of the installed Keras, applied once when Keras is
imported (``epi_orm_keras/__init__.py``); each leaves Keras' results unchanged
and is a no-op where Keras lacks the code it works around."""

from __future__ import annotations

SKIPSET_TYPES = ("Layer", "Functional", "Sequential", "Operation", "Optimizer", "Metric", "Loss")
"""The object types whose saving skip sets :func:`cache_saving_skipsets` fills in."""

SKIPSET_KEY = "saving_attr_skiplist_{}"
"""The Keras global-state key that ``get_attr_skipset`` reads, by object type."""


def cache_saving_skipsets() -> list[str]:
    """Fill in the cache that ``keras.src.saving.saving_lib.get_attr_skipset``
    reads but never writes.

    Keras 3.16 stores each type's set of attributes to skip under
    ``saving_attr_skipset_<type>`` and looks it up under
    ``saving_attr_skiplist_<type>``, so every layer saved or loaded builds a
    throw-away reference ``Layer()`` to recompute the same set (for this
    180-layer model, a large share of a ``.keras`` save: benchmarks/RESULTS.md,
    "Saving a .keras file"). Storing the set under the key it reads gives the
    same files (tests/test_keras_fixes.py). Keras' global state is per thread
    and ``keras.backend.clear_session()`` empties it: there the sets are
    recomputed as before.

    Returns:
        The types filled in: none where Keras has no such function, or on a
        second call.
    """
    try:
        from keras.src.backend.common import global_state
        from keras.src.saving import saving_lib
    except ImportError:
        return []
    if not hasattr(saving_lib, "get_attr_skipset"):
        return []
    filled = []
    for obj_type in SKIPSET_TYPES:
        key = SKIPSET_KEY.format(obj_type)
        if global_state.get_global_attribute(key) is None:
            try:
                skipset = saving_lib.get_attr_skipset(obj_type)
            except Exception:           # a Keras that changed the function: its own path
                continue
            global_state.set_global_attribute(key, skipset)
            filled.append(obj_type)
    return filled
